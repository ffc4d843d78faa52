"""`python -m unik3d_blender` with several photos, a folder or a glob: one .blend, one collection
per photo, each what a run of that photo alone makes; per-photo outputs into a folder; bad input
anywhere in the list refused in one line before any work, nothing written.

The real command line as a subprocess with the real worker (this interpreter, fixture weights);
the .blend files are then opened here with the bpy module and compared collection by collection.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

pytest.importorskip("bpy")
pytest.importorskip("torch")

from tests.cli_run import run_cli  # noqa: E402
from tests.test_batch import _assert_same, _describe, _photos, _unreadable  # noqa: E402



def _collections(path: Path) -> dict:
    """{collection name: description} of the reconstructions in a .blend, the row offset along
    X taken out."""
    import bpy
    bpy.ops.wm.open_mainfile(filepath=str(path))
    out = {}
    for coll in bpy.context.scene.collection.children:
        rig = next(o for o in coll.objects if o.type == 'EMPTY')
        out[coll.name] = _describe(coll, float(rig.get("unik3d_row_offset", 0.0)))
    bpy.ops.wm.read_homefile(use_empty=True)
    return out


@pytest.fixture(scope="module")
def weights(fixture_checkpoint):
    return ["--weights", fixture_checkpoint("vits"), "--resolution-level", "0"]


def _refused(proc, *folders: Path, before: dict, needle: str) -> None:
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], lines
    for folder in folders:
        assert sorted(os.listdir(folder)) == before[folder], folder


def test_three_photos_make_one_blend_each_collection_as_its_single_run(tmp_path, weights):
    alpha, beta, gamma = _photos(tmp_path / "set", ("alpha", "beta", "gamma"))
    out, plys = tmp_path / "out", tmp_path / "plys"
    out.mkdir()
    plys.mkdir()
    proc = run_cli([alpha, beta, gamma, "-o", out / "set.blend", *weights, "--ply", plys], tmp_path / "tmp")
    assert proc.returncode == 0, proc.stderr[-3000:]
    # Progress says which photo of how many; the last lines name each collection built.
    assert "photo 2/3 beta.png: network" in proc.stderr
    assert "built 3 photos: 'alpha', 'beta', 'gamma'" in proc.stderr
    assert sorted(os.listdir(out)) == ["set.blend"]
    assert sorted(os.listdir(plys)) == ["alpha.ply", "beta.ply", "gamma.ply"]
    assert os.listdir(tmp_path / "tmp") == []

    singles = {}
    for photo in (alpha, beta, gamma):
        alone = tmp_path / f"alone_{photo.stem}"
        alone.mkdir()
        proc = run_cli([photo, "-o", alone / "r.blend", *weights, "--ply", alone / "r.ply"], tmp_path / "tmp")
        assert proc.returncode == 0, proc.stderr[-3000:]
        singles.update(_collections(alone / "r.blend"))
        # Each photo's PLY is the one its own run writes (where its own run puts it).
        assert (plys / f"{photo.stem}.ply").read_bytes() == (alone / "r.ply").read_bytes()
    batch = _collections(out / "set.blend")
    assert sorted(batch) == ["alpha", "beta", "gamma"]
    _assert_same(batch, singles)


def test_a_folder_and_a_glob_and_shared_names(tmp_path, weights):
    _photos(tmp_path / "set", ("b", "a"))
    _photos(tmp_path / "more", ("a",))
    previews = tmp_path / "previews"
    previews.mkdir()
    proc = run_cli([tmp_path / "set", str(tmp_path / "more" / "*.png"), "-o", tmp_path / "set.blend", *weights,
                    "--outputs", "mesh,camera", "--preview", previews, "--prediction", previews], tmp_path / "tmp")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "built 3 photos: 'a', 'b', 'a.001'" in proc.stderr   # the folder in natural order, then the glob
    assert sorted(os.listdir(previews)) == ["a.001.npz", "a.001.png", "a.npz", "a.png", "b.npz", "b.png"]
    assert sorted(_collections(tmp_path / "set.blend")) == ["a", "a.001", "b"]


def test_bad_input_in_the_list_is_refused_before_any_work(tmp_path, weights):
    """A missing or unreadable photo, a folder or pattern without photos, a file output with
    two photos: one line, exit 2, nothing written (not even a .blend), no worker started."""
    alpha, beta = _photos(tmp_path / "set")
    bad = _unreadable(tmp_path / "set")
    (tmp_path / "text.jpg").write_text("not a photo\n")
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.ply").write_bytes(b"the user's own")
    before = {out: sorted(os.listdir(out)), tmp_path / "set": sorted(os.listdir(tmp_path / "set"))}
    blend = ["-o", out / "set.blend", *weights]
    for args, needle in (([alpha, bad, beta], f"{bad}: broken PNG image"),
                         ([alpha, tmp_path / "text.jpg"], f"{tmp_path / 'text.jpg'}: not a JPEG image"),
                         ([alpha, tmp_path / "gone.png", beta], f"{tmp_path / 'gone.png'}: no such file"),
                         ([alpha, empty], "no photos in this folder"),
                         ([str(tmp_path / "set" / "*.tif")], "no file matches this pattern"),
                         ([alpha, beta, "--ply", out / "old.ply"], "--ply with 2 photos names an existing folder"),
                         ([alpha, beta, "--ply", out / "new"], "names an existing folder"),
                         ([alpha, beta, "--export-scene", out / "s.usda"], "names one file"),
                         ([alpha, beta, "--preview", tmp_path / "set"], "would overwrite the input (photo 1"),
                         ([alpha, beta, "--frames", "1"], "several photos are reconstructed without --frames")):
        proc = run_cli([*args, *blend], tmp_path / "tmp")
        _refused(proc, out, tmp_path / "set", before=before, needle=needle)
        assert "photo 1/" not in proc.stderr     # refused before the worker was asked anything
    assert os.listdir(tmp_path / "tmp") == []


def test_ply_folder_with_two_photos_writes_one_per_photo(tmp_path, weights):
    alpha, beta = _photos(tmp_path / "set")
    plys = tmp_path / "plys"
    plys.mkdir()
    proc = run_cli([alpha, beta, "-o", tmp_path / "set.blend", *weights, "--ply", plys, "--outputs", "points"],
                   tmp_path / "tmp")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert sorted(os.listdir(plys)) == ["alpha.ply", "beta.ply"]
    assert f"wrote {plys / 'beta.ply'}" in proc.stderr
    heads = [(plys / n).read_bytes()[:200] for n in ("alpha.ply", "beta.ply")]
    assert all(b"element vertex 1728" in h for h in heads)


def test_a_batch_is_built_again_from_the_folder_its_predictions_were_kept_in(tmp_path, weights):
    """--prediction FOLDER keeps <photo name>.npz for each photo; --from-prediction FOLDER builds
    the batch again from them without the network: each collection and file exactly what a run
    of that photo alone from its file makes, and the geometry that of the network run."""
    import numpy as np
    alpha, beta = _photos(tmp_path / "set")
    preds, first, again = tmp_path / "preds", tmp_path / "first", tmp_path / "again"
    for folder in (preds, first, again):
        folder.mkdir()
    proc = run_cli([alpha, beta, "-o", first / "set.blend", *weights, "--prediction", preds, "--ply", first],
                   tmp_path / "tmp")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert sorted(os.listdir(preds)) == ["alpha.npz", "beta.npz"]
    def cli(*args):
        # A Python that does not exist: a rebuild never starts a worker.
        return run_cli(list(args), tmp_path / "tmp", python=tmp_path / "no" / "python")
    proc = cli(alpha, beta, "-o", again / "set.blend", "--from-prediction", preds, "--ply", again)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "network" not in proc.stderr and "built 2 photos: 'alpha', 'beta'" in proc.stderr
    singles = {}
    for photo in (alpha, beta):
        alone = tmp_path / f"alone_{photo.stem}"
        alone.mkdir()
        # One photo takes its file, or the folder (where it finds <photo name>.npz).
        kept = preds / f"{photo.stem}.npz" if photo == alpha else preds
        proc = cli(photo, "-o", alone / "r.blend", "--from-prediction", kept, "--ply", alone / "r.ply")
        assert proc.returncode == 0, proc.stderr[-3000:]
        singles.update(_collections(alone / "r.blend"))
        assert (again / f"{photo.stem}.ply").read_bytes() == (alone / "r.ply").read_bytes()
    _assert_same(_collections(again / "set.blend"), singles)
    # Against the network's own run: the same rigs and points (the fixture model's rays are unit
    # only to 1e-2, and a file's points are made again from its rays and distances).
    net, rebuilt = _collections(first / "set.blend"), _collections(again / "set.blend")
    for coll in ("alpha", "beta"):
        for name, obj in net[coll].items():
            np.testing.assert_allclose(rebuilt[coll][name]["matrix"], obj["matrix"], atol=1e-6)
            if "co" in obj:
                scale = np.abs(obj["co"]).max()
                np.testing.assert_allclose(rebuilt[coll][name]["co"], obj["co"], atol=0.01 * scale)


def test_from_prediction_folder_refusals(tmp_path, weights):
    """A photo without its file, a file where two photos need a folder, outputs onto the kept
    predictions, a broken file behind a sound header: one line, exit 2, nothing written."""
    import numpy as np
    alpha, beta = _photos(tmp_path / "set")
    preds, out = tmp_path / "preds", tmp_path / "out"
    preds.mkdir()
    out.mkdir()
    proc = run_cli([alpha, beta, "-o", out / "made.blend", *weights, "--prediction", preds], tmp_path / "tmp")
    assert proc.returncode == 0, proc.stderr[-3000:]
    os.remove(out / "made.blend")
    np.savez(preds / "bad.npz", rays=np.zeros((4, 4, 2), np.float32), distance=np.ones((4, 4), np.float32))
    before = {out: [], preds: sorted(os.listdir(preds))}
    blend = ["-o", out / "set.blend"]
    gamma, = _photos(tmp_path / "more", ("gamma",))
    bad_values = tmp_path / "badvalues"
    bad_values.mkdir()
    for name in ("alpha", "beta"):
        with np.load(preds / f"{name}.npz") as data:
            arrays = {k: data[k] for k in data.files}
        if name == "beta":
            arrays["distance"] = -arrays["distance"]
        np.savez(bad_values / f"{name}.npz", **arrays)
    before[bad_values] = sorted(os.listdir(bad_values))
    for args, needle in (
            ([alpha, gamma, "--from-prediction", preds],
             f"{preds / 'gamma.npz'}: no prediction for photo 2, gamma.png"),
            ([alpha, beta, "--from-prediction", preds / "alpha.npz"], "names the folder their predictions are in"),
            ([alpha, beta, "--from-prediction", preds, "--prediction", preds],
             "--prediction would overwrite the input (--from-prediction, photo 1)"),
            ([tmp_path / "more", "--from-prediction", preds], f"{preds / 'gamma.npz'}: no prediction for photo 1"),
            ([alpha, beta, "--from-prediction", bad_values], f"{bad_values / 'beta.npz'}: key 'distance' has")):
        proc = run_cli([*args, *blend], tmp_path / "tmp")
        _refused(proc, out, preds, bad_values, before=before, needle=needle)
        assert "photo 1/" not in proc.stderr     # refused before any photo was built
    (preds / "beta.npz").rename(preds / "beta.kept")
    (preds / "bad.npz").rename(preds / "beta.npz")
    proc = run_cli([alpha, beta, "--from-prediction", preds, *blend], tmp_path / "tmp")
    _refused(proc, out, before={out: []}, needle="key 'rays' has shape (4, 4, 2), expected H×W×3")
    assert "photo 1/" not in proc.stderr
