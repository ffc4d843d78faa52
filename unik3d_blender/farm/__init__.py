"""A shot as a render-farm job: an Open Job Description bundle (AWS Deadline Cloud, `openjd run`)
and a Flamenco job type, whose Infer tasks run `python -m model frames` on nodes without Blender
and whose Build task makes the .blend from the per-frame predictions.

bpy-free: the bundle is written by the command line and by the strip panel alike.
"""
