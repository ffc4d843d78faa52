"""The Blender camera rig: the rig empty and fitted camera, the exact OSL ray-map camera and its
shader, the ray fan, camera export (FBX/ABC/USD), the Movie Clip lens and ST-map files."""
