"""Fine-tune a UniK3D checkpoint (official or ours) on your own RGB + depth/distance + camera data.

    python -m training.finetune --weights WEIGHTS --data DIR [DIR ...] --out OUT [--steps 1000]

WEIGHTS is anything `model.load` accepts that is local (a .safetensors file, a snapshot folder,
or a hub id already in the Hugging Face cache). The data layout is in docs/FINETUNE.md. OUT gets a
checkpoint in the official layout (config.json + model.safetensors) that `model.load(OUT)`, the CLI
and the add-on use like the official ones, plus train_state.pt for `--resume`.

The defaults follow the official recipe scaled to a short run: small learning rates (decoder
2e-5, encoder 1e-6), encoder LayerNorms frozen, predicted (detached) rays for the conditioning
(no GT-ray curriculum), gradient ×0.1 into the class tokens, EMA 0.999, and the checkpoint's own
inference pixel band kept (`--infer-pixels LOW,HIGH` sets a new one).
"""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

from model.errors import UniK3DError
from .train import TrainConfig, run_cli

FINETUNE_DEFAULTS = TrainConfig(
    steps=1000, batch=2, size="518x392", lr=2e-5, encoder_lr=1e-6, final_lr=1e-7, warmup=50,
    ema=0.999, freeze_encoder_norm=True, gt_tau=0.0, jitter=0.2, gamma=0.2, grayscale=0.05,
    zoom=(1.0, 1.25), log_every=10, save_every=250,
)


def main(argv: Sequence[str] | None = None) -> int:
    def extra(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--weights", help="the checkpoint to start from (required unless --resume)")

    def adjust(args: argparse.Namespace, cfg: TrainConfig) -> TrainConfig:
        if args.weights:
            cfg.init = args.weights
        elif not args.resume:
            raise UniK3DError("--weights: name the checkpoint to fine-tune (e.g. a snapshot folder of "
                              "lpiccinelli/unik3d-vits)")
        if not cfg.data:
            raise UniK3DError("--data: name at least one folder in the docs/FINETUNE.md layout")
        return cfg

    return run_cli(argv, FINETUNE_DEFAULTS, "python -m training.finetune",
                   "Fine-tune a UniK3D checkpoint on RGB + depth/distance + camera samples.",
                   extra, adjust)


if __name__ == "__main__":
    sys.exit(main())
