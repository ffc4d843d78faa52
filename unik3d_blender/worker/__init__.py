"""The inference worker seen from Blender: the client that starts and talks to
`python -m model.worker`, its protocol, and the managed runtime it runs in (`runtime/`)."""
