"""Training, fine-tuning and evaluation of UniK3D; never shipped in the extension.

`python -m training.train`, `python -m training.finetune`, `python -m training.evaluate`; the
network itself and everything inference needs stay in `model/`.
"""
