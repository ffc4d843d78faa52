"""`python -m unik3d_blender ...`: the command lines (cli/): one photo, a video, the runtime install."""
from .cli import exits

exits.hold_from_start()

from .cli import main  # noqa: E402  (after the Ctrl-C handler: see exits.hold_from_start)

if __name__ == "__main__":
    exits.exit_quietly(main())
