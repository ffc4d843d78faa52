#!/usr/bin/env bash
# Reconstruct the bundled samples: the room photo into out/sample.blend + out/sample_preview.png
# (+ out/sample.glb), the street panorama into out/pano.blend + out/pano_preview.png.
#
#   scripts/demo.sh            (set UNIK3D_WEIGHTS=... to use real weights, e.g. an HF snapshot)
#
# Uses the bundled demo model (model/weights_demo: small, synthetic-only, says so in its output).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
PY=.venv/bin/python
mkdir -p out
WEIGHTS_ARGS=()
if [ -n "${UNIK3D_WEIGHTS:-}" ]; then
  WEIGHTS_ARGS=(--weights "$UNIK3D_WEIGHTS")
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
