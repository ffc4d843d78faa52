"""Placing the rig in the world: the floor fit (`floor.py`, numpy only) and standing, levelling
and scaling the rig in Blender (`placement.py`)."""
