"""One photo → a rig in the scene: the options and their checks, prediction files, the job that
drives the worker, the build from a prediction and the head start made while the network runs."""
