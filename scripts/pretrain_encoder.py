"""
Pretrain the image encoder on the images of robomimic-format demonstrations with the HILP / first-occupancy Hilbert
representation objective (Park et al., 2024), and save a checkpoint that the policies load with
``ImageDictExtractor(encoder_mode="frozen", encoder_checkpoint=PATH)``.

Example (the paper: 50 demonstrations, 50K gradient steps)::

    python scripts/pretrain_encoder.py --demos demos/vacuum_grasp_50.hdf5 --out encoders/hilp_vacuum_grasp.pt --steps 50000
"""

from __future__ import annotations

import argparse
import time

import torch as th

from sb3_simplified_q.common.extractors import save_encoder
from sb3_simplified_q.common.hilp import pretrain_hilp
from sb3_simplified_q.data.sources import load_demos


def image_key_of(dataset, image_key: str | None) -> str:
    """The image key to pretrain on: the given one, else the only uint8 image key of the dataset."""
    observations = dataset.episodes[0].observations
    candidates = [key for key, value in observations.items() if value.ndim == 4 and value.dtype.name == "uint8"]
    if image_key is not None:
        return image_key
    if len(candidates) != 1:
        raise ValueError(f"Pass --image-key: the dataset has {len(candidates)} image keys {candidates}")
    return candidates[0]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", nargs="+", required=True, help="Demo source(s): HDF5 files, minari:<id>, folders")
    parser.add_argument("--out", required=True, help="checkpoint to write (.pt)")
    parser.add_argument("--filter-key", default=None, help="mask/<filter> of the HDF5 to use")
    parser.add_argument("--image-key", default=None, help="observation key of the images (default: the only one)")
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--expectile", type=float, default=0.95)
    parser.add_argument("--tau", type=float, default=0.005)
    parser.add_argument("--ensemble", type=int, default=2)
    parser.add_argument("--p-trajectory-goal", type=float, default=0.625)
    parser.add_argument("--channels", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--hidden-dim", type=int, default=256)
    parser.add_argument("--latent-dim", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args(argv)
    if args.threads is not None:
        th.set_num_threads(args.threads)

    dataset = load_demos(args.demos, filter_key=args.filter_key)
    image_key = image_key_of(dataset, args.image_key)
    start = time.perf_counter()
    encoder, losses = pretrain_hilp(
        dataset,
        image_key,
        steps=args.steps,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        gamma=args.gamma,
        expectile=args.expectile,
        tau=args.tau,
        n_ensemble=args.ensemble,
        p_trajectory_goal=args.p_trajectory_goal,
        encoder_kwargs=dict(channels=tuple(args.channels), hidden_dim=args.hidden_dim, latent_dim=args.latent_dim),
        seed=args.seed,
        device=args.device,
    )
    window = max(1, min(100, len(losses) // 10))
    metadata = {
        "objective": "hilp",
        "demos": [str(path) for path in args.demos],
        "image_key": image_key,
        "steps": args.steps,
        "batch_size": args.batch_size,
        "gamma": args.gamma,
        "expectile": args.expectile,
        "first_loss": float(sum(losses[:window]) / window) if losses else None,
        "final_loss": float(sum(losses[-window:]) / window) if losses else None,
        "seconds": time.perf_counter() - start,
    }
    save_encoder(args.out, encoder, metadata)
    print(
        f"HILP pretraining on {dataset.num_episodes} episodes ({len(dataset)} transitions) of {image_key!r}: "
        f"{args.steps} steps in {metadata['seconds']:.0f} s, loss {metadata['first_loss']} -> {metadata['final_loss']}; "
        f"saved {args.out}"
    )
    return metadata


if __name__ == "__main__":
    main()
