"""Export the newest training checkpoint of a run as a small inference checkpoint.

    python recipes/export_checkpoint.py runs/df_train/StackCube-v1/stage checkpoints/StackCube-v1/df_stage.pt
    python recipes/export_checkpoint.py runs/x/checkpoints/step_000006000.pt head.pt --weights-dtype float16
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from forge_tree.training.checkpoint import export_inference_checkpoint, latest_checkpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="a df_train out_dir (its checkpoints/ is searched) or a checkpoint file")
    parser.add_argument("out", help="where to write the inference checkpoint")
    parser.add_argument("--weights-dtype", choices=["float32", "float16", "bfloat16"], default="float32",
                        help="storage type of the weights (16 bits: half the file; loaded back as float32)")
    args = parser.parse_args()
    src = Path(args.run)
    if src.is_dir():
        found = latest_checkpoint(src / "checkpoints")
        if found is None:
            raise SystemExit(f"no checkpoint in {src / 'checkpoints'}")
        src = found
    dtype = None if args.weights_dtype == "float32" else getattr(torch, args.weights_dtype)
    path = export_inference_checkpoint(src, args.out, weights_dtype=dtype)
    print(f"{src} -> {path} ({path.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
