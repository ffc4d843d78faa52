"""The managed inference runtime: a Python environment of its own, next to Blender, that the
add-on creates, checks, repairs, updates and removes.

Torch never enters Blender's process (the worker runs in this environment's interpreter), and
nothing is ever installed into Blender's own site-packages. This package does not need bpy, so
the preferences, the operators and `python -m unik3d_blender --install-runtime` share it:

- `pins`: the pinned package set (`requirements.txt`) and its fingerprint.
- `torch_build`: which torch build fits this machine (a pure decision, plus driver detection).
- `environment`: where a runtime lives, its completion marker, its status, its removal.
- `install`: the installer job (venv + pip in a subprocess, progress, cancel, log file).
"""
