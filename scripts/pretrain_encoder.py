"""
Pretrain the image encoder on the images of robomimic-format demonstrations with the HILP / first-occupancy Hilbert
representation objective (Park et al., 2024), and save a checkpoint that the policies load with
``ImageDictExtractor(encoder_mode="frozen", encoder_checkpoint=PATH)``.

Example (the paper: 50 demonstrations, 50K gradient steps)::

    python scripts/pretrain_encoder.py --demos demos/vacuum_grasp_50.hdf5 --out encoders/hilp_vacuum_grasp.pt --steps 50000

A run saves its training state every ``--checkpoint-every`` steps (``<out>.state``, written atomically); ``--resume``
continues a stopped run from it, and gives the encoder of an uninterrupted run.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import sys
import time

import torch as th

from sb3_simplified_q.common.extractors import save_encoder, write_manifest
from sb3_simplified_q.common.hilp import HilpTrainer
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


def encoder_metadata(
    args: argparse.Namespace, image_key: str, images_sha256: str, trainer: HilpTrainer, seconds: float
) -> dict:
    """The metadata saved with an encoder: its objective and settings, the demo images' checksum, the losses."""
    losses = trainer.losses
    window = max(1, min(100, len(losses) // 10))
    return {
        "objective": "hilp",
        "demos": [str(path) for path in args.demos],
        "demo_images_sha256": images_sha256,
        "image_key": image_key,
        "steps": trainer.step,
        "batch_size": args.batch_size,
        "learning_rate": args.lr,
        "gamma": args.gamma,
        "expectile": args.expectile,
        "seed": args.seed,
        "first_loss": float(sum(losses[:window]) / window) if losses else None,
        "final_loss": float(sum(losses[-window:]) / window) if losses else None,
        "seconds": seconds,
    }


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
    parser.add_argument(
        "--env", default=None, help="Record the demos with this env's scripted demonstrator when --demos is missing"
    )
    parser.add_argument("--env-kwargs", default="{}", help="JSON keyword arguments of --env")
    parser.add_argument("--n-demos", type=int, default=50, help="Demos to record (with --env)")
    parser.add_argument("--demo-seed", type=int, default=0, help="Seed of the recorded demos (with --env)")
    parser.add_argument(
        "--manifest",
        action="store_true",
        help="Also write <out stem>.json: the command, the demos' seed and checksum, the checkpoint's SHA-256 "
        "(what load_encoder checks; the shipped encoders have one)",
    )
    parser.add_argument(
        "--checkpoint-every", type=int, default=250, help="Steps between two saves of the training state (<out>.state)"
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="Continue from <out>.state when it is there (also a finished run, with a larger --steps)",
    )
    parser.add_argument(
        "--snapshots", type=int, nargs="*", default=[], help="Steps at which to also save the encoder as <out stem>_<step>.pt"
    )
    args = parser.parse_args(argv)
    if args.threads is not None:
        th.set_num_threads(args.threads)

    if args.env is not None:
        if len(args.demos) != 1:
            raise ValueError("--env records one demo file: pass one --demos path")
        from sb3_simplified_q.envs import ensure_demos

        ensure_demos(args.demos[0], args.env, json.loads(args.env_kwargs), n=args.n_demos, seed=args.demo_seed)
    dataset = load_demos(args.demos, filter_key=args.filter_key)
    image_key = image_key_of(dataset, args.image_key)
    settings = {
        "image_key": image_key,
        "batch_size": args.batch_size,
        "learning_rate": args.lr,
        "gamma": args.gamma,
        "expectile": args.expectile,
        "tau": args.tau,
        "n_ensemble": args.ensemble,
        "p_trajectory_goal": args.p_trajectory_goal,
        "encoder_kwargs": dict(channels=tuple(args.channels), hidden_dim=args.hidden_dim, latent_dim=args.latent_dim),
        "seed": args.seed,
    }
    trainer = HilpTrainer(dataset, **settings, device=args.device)
    stored_settings = json.loads(json.dumps(settings))  # as the state file holds them (tuples as lists)
    images_sha256 = hashlib.sha256(trainer.index.frames.tobytes()).hexdigest()
    state_path = args.out + ".state"
    seconds = 0.0
    if args.resume and os.path.exists(state_path):
        state = th.load(state_path, map_location=args.device, weights_only=False)
        if state["settings"] != stored_settings or state["images_sha256"] != images_sha256:
            raise ValueError(
                f"{state_path}: its run had other settings or demo images ({state['settings']}), not {settings}: "
                "pass the same arguments, or start again without --resume"
            )
        trainer.load_state_dict(state["trainer"])
        seconds = state["seconds"]
        print(f"Resumed HILP pretraining from {state_path} at step {trainer.step}")
    snapshots = sorted(step for step in set(args.snapshots) if 0 < step < args.steps)
    stops = sorted({*range(args.checkpoint_every, args.steps, args.checkpoint_every), *snapshots, args.steps})
    for stop in stops:
        if stop <= trainer.step:
            continue
        start = time.perf_counter()
        trainer.train(stop - trainer.step)
        seconds += time.perf_counter() - start
        if stop in snapshots:
            root, ext = os.path.splitext(args.out)
            snapshot = f"{root}_{stop}{ext or '.pt'}"
            save_encoder(snapshot, trainer.encoder(), encoder_metadata(args, image_key, images_sha256, trainer, seconds))
            print(f"step {stop}: saved {snapshot}")
        if stop == args.steps or args.checkpoint_every > 0:  # the training state, written atomically (kept at the end)
            state = {"trainer": trainer.state_dict(), "settings": stored_settings}
            state.update(images_sha256=images_sha256, seconds=seconds)
            tmp = f"{state_path}.tmp"
            th.save(state, tmp)
            os.replace(tmp, state_path)
    metadata = encoder_metadata(args, image_key, images_sha256, trainer, seconds)
    save_encoder(args.out, trainer.encoder(), metadata)
    if args.manifest:
        command = ["python", "scripts/pretrain_encoder.py", *(sys.argv[1:] if argv is None else argv)]
        demos = {"demos": [os.path.basename(str(path)) for path in args.demos], "demo_images_sha256": images_sha256}
        if args.env is not None:
            demos.update(env=args.env, env_kwargs=json.loads(args.env_kwargs), n_demos=args.n_demos, demo_seed=args.demo_seed)
        training = {key: metadata[key] for key in ("steps", "batch_size", "learning_rate", "seed", "final_loss", "seconds")}
        write_manifest(args.out, command=shlex.join(command), **demos, training=training)
    print(
        f"HILP pretraining on {dataset.num_episodes} episodes ({len(dataset)} transitions) of {image_key!r}: "
        f"{args.steps} steps in {metadata['seconds']:.0f} s, loss {metadata['first_loss']} -> {metadata['final_loss']}; "
        f"saved {args.out}"
    )
    return metadata


if __name__ == "__main__":
    main()
