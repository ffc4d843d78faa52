# Extension entry point. Blender imports this folder as a package (`bl_ext.<repo>.unik3d`, or a
# legacy add-on folder) and calls register(). pytest, which sees the repository root as a package
# named after whatever folder it was cloned into (often not a valid Python name), imports the
# file on its own: there is nothing to register then, and nothing to import.
if __package__:
    from .unik3d_blender import register, unregister  # noqa: F401
