"""Ray and lens maths, numpy only (no bpy, no torch): a Blender camera's properties ↔ per-pixel
rays, the network ray grid, camera fitting, the official camera JSON, lens-distortion fits and
ST-map maths. Every module here imports where Blender cannot (tests/test_numpy_only.py)."""
