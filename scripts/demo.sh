#!/usr/bin/env bash
# Reconstruct the bundled samples: the room photo into out/sample.blend + out/sample_preview.png
# (+ out/sample.glb), the street panorama into out/pano.blend + out/pano_preview.png.
#
#   scripts/demo.sh            (set UNIK3D_WEIGHTS=... to use real weights, e.g. an HF snapshot)
#
# Uses the bundled demo model (model/weights_demo: small, synthetic-only, says so in its output).
# Without it (a checkout that dropped the weights) it writes the deterministic *fixture* weights
# from ../shared/unik3d into out/weights/: untrained placeholders, so the pipeline runs end to end
# but the geometry they produce is meaningless.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
PY=.venv/bin/python
mkdir -p out
WEIGHTS_ARGS=()
if [ -n "${UNIK3D_WEIGHTS:-}" ]; then
  WEIGHTS_ARGS=(--weights "$UNIK3D_WEIGHTS")
elif ! $PY -c "import sys; sys.path.insert(0, '.'); from model.weights import default_weights; default_weights()" 2>/dev/null; then
  SHARED=${UNIK3D_SHARED:-../shared/unik3d}
  FIXTURE=out/weights/fixture_vits.safetensors
  if [ ! -f "$FIXTURE" ]; then
    if [ ! -f "$SHARED/fixture_weights.py" ]; then
      echo "demo: no bundled weights and no $SHARED/fixture_weights.py; set UNIK3D_WEIGHTS" >&2
      exit 1
    fi
    mkdir -p out/weights
    $PY "$SHARED/fixture_weights.py" "$SHARED/keys_vits.json" "$FIXTURE"
  fi
  echo "demo: NOTE: no trained weights are bundled yet, using UNTRAINED PLACEHOLDER (fixture) weights"
  echo "demo:       from $FIXTURE - the reconstruction will look like noise (model/weights_demo is missing)."
  echo "demo:       For a real result: UNIK3D_WEIGHTS=/path/to/unik3d-vits scripts/demo.sh"
  WEIGHTS_ARGS=(--weights "$FIXTURE")
fi
# Resolution level 0 (the smallest network input) keeps the CPU demo quick.
# The room photo is reconstructed along its known camera (samples/room_camera.json), as for a
# plate whose lens you know: the demo model estimates the camera of its synthetic kind of
# scene, not of this furnished room (model/weights_demo/README.md). With real weights, or
# UNIK3D_ROOM_CAMERA= (empty), the model estimates it.
ROOM_CAMERA=${UNIK3D_ROOM_CAMERA-samples/room_camera.json}
CAMERA_ARGS=()
if [ -n "$ROOM_CAMERA" ] && [ -z "${UNIK3D_WEIGHTS:-}" ]; then
  CAMERA_ARGS=(--camera "$ROOM_CAMERA")
fi
$PY -m unik3d_blender samples/room.jpg "${WEIGHTS_ARGS[@]}" "${CAMERA_ARGS[@]}" --resolution-level 0 \
  -o out/sample.blend --preview out/sample_preview.png --glb out/sample.glb
# The panorama: its camera (a 360° equirectangular one) is estimated by the model.
$PY -m unik3d_blender samples/street_pano.jpg "${WEIGHTS_ARGS[@]}" --resolution-level 0 \
  -o out/pano.blend --preview out/pano_preview.png
echo "demo: open out/sample.blend (the room) or out/pano.blend (the panorama) in Blender;"
echo "demo: the preview renders are out/sample_preview.png and out/pano_preview.png"
