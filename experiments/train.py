"""``python -m experiments.train``: train D&D (or a baseline/ablation) — thin over dnd_jax.train.

With no arguments it trains the small config on the embedded default data set (built on first use
by ``dnd_jax.data.dataset.build`` into ``data_out/default``). Examples::

    python -m experiments.train --out runs/dnd
    python -m experiments.train --data data_out/default --config paper --epochs 30 --out runs/dnd_paper
    python -m experiments.train --variant accnet --out runs/accnet
    python -m experiments.train --out runs/dnd --resume        # continue after a kill
    python -m experiments.train --noise mediapipe --out runs/dnd_mp  # MediaPipe-like input noise

Stage "backbone" (``dnd_jax.train_backbone``): the kinematic backbone on a data set's rendered
crops, the dynamics networks kept bit-identical from ``--init`` (a dynamics checkpoint), so the
saved ``best``/``last`` are complete models for ``dnd_jax.infer``::

    python -m experiments.make_data --out data_out/crops64 --crop 64 --workers 16
    python -m experiments.train --stage backbone --data data_out/crops64 \
        --init dnd_jax/assets/checkpoints/default --out runs/backbone --epochs 30

``--backbone small|medium|paper`` replaces the init's backbone by a fresh one of that size
(``train_backbone.BACKBONE_PRESETS``; the crops must match: 64 px for small and medium, 256 for
paper); ``init`` (default) keeps and fine-tunes the init's. ``--time-limit S`` stops after the
epoch that passes S seconds (continue with ``--resume``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from dnd_jax import model as model_lib
from dnd_jax import train as train_lib

DEFAULT_DATA = Path("data_out/default")
SKIPPED = ("lr_drops",)  # TrainConfig fields without a flag
PRESETS = ("small", "medium", "paper")  # train_backbone.BACKBONE_PRESETS


def model_config(args) -> model_lib.ModelConfig:
    cfg = model_lib.ModelConfig.paper() if args.config == "paper" else model_lib.ModelConfig.small()
    net = cfg.net.replace(variant=args.variant, ifc=not args.no_ifc, attentive_pd=not args.no_attentive_pd)
    ro = cfg.rollout.replace(qp=not args.no_qp, qp_cfg=dataclasses.replace(cfg.rollout.qp_cfg,
                                                                           nonpenetration=not args.no_nonpen))
    return cfg.replace(net=net, rollout=ro, train_contact_mode="hard" if args.no_pct else "gumbel")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=None, help="a make_data folder (default: the embedded set)")
    p.add_argument("--out", type=Path, default=Path("runs/dnd"), help="run folder (checkpoints, metrics.jsonl)")
    p.add_argument("--config", choices=("small", "paper"), default="small", help="network widths")
    p.add_argument("--variant", choices=("dnd", "accnet", "velnet"), default="dnd")
    p.add_argument("--no-ifc", action="store_true", help="ablation w/o IFC (root residual force)")
    p.add_argument("--no-pct", action="store_true", help="ablation w/o PCT (hard contacts in training)")
    p.add_argument("--no-attentive-pd", action="store_true", help="ablation w/o attentive PD (meta-PD)")
    p.add_argument("--no-qp", action="store_true", help="no constrained update")
    p.add_argument("--no-nonpen", action="store_true", help="no non-penetration rows")
    p.add_argument("--pd", choices=("implicit", "explicit"), default=None,
                   help="the rollout's PD rule (RolloutConfig.pd; default: implicit, or the --init "
                        "checkpoint's own rule)")
    choices = {"stage": train_lib.STAGES, "noise": train_lib.NOISES}
    for f in dataclasses.fields(train_lib.TrainConfig):
        if f.name in SKIPPED:
            continue
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default,
                       choices=choices.get(f.name), help=f"TrainConfig.{f.name} (default {f.default})")
    p.add_argument("--init", type=Path, default=None,
                   help="start from this checkpoint folder (its model config is used; stage backbone keeps its "
                        "dynamics networks as they are)")
    p.add_argument("--backbone", choices=("init",) + tuple(PRESETS), default="init",
                   help="stage backbone: 'init' trains the init's (or --config's) backbone further; a preset "
                        "replaces it by a fresh one of that size")
    p.add_argument("--time-limit", type=float, default=None, help="stop after the epoch that passes this many "
                                                                  "seconds (then --resume)")
    p.add_argument("--resume", action="store_true", help="resume from the run folder's latest checkpoint")
    p.add_argument("--max-windows", type=int, default=None, help="use at most this many training windows")
    return p


def main(argv=None) -> None:
    args = parser().parse_args(argv)
    from dnd_jax import jaxcache

    jaxcache.enable()
    import jax

    from dnd_jax import checkpoint as ckpt_lib
    from dnd_jax import train_backbone
    from dnd_jax.data import dataset

    data = args.data
    if data is None:
        data = DEFAULT_DATA
        if not (data / "manifest.json").exists():
            print(f"building the embedded default data set into {data} (once) …")
            dataset.build(data)
    tc = train_lib.TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(train_lib.TrainConfig)
                                  if f.name not in SKIPPED})
    params = None
    if args.init is not None:
        params, cfg = ckpt_lib.load(args.init)
        print(f"--init {args.init}: model config from the checkpoint (--config and the variant flags are ignored)")
    else:
        cfg = model_config(args)
    if args.pd is not None:  # e.g. continue a checkpoint trained with the explicit rule under the implicit one
        cfg = cfg.replace(rollout=cfg.rollout.replace(pd=args.pd))
    if args.backbone != "init":
        if tc.stage != "backbone":
            raise SystemExit("--backbone: only with --stage backbone")
        if params is None:
            params = model_lib.init_params(jax.random.key(tc.seed, impl="rbg"), cfg)
        params, cfg = train_backbone.with_backbone(params, cfg, train_backbone.BACKBONE_PRESETS[args.backbone],
                                                   jax.random.key(tc.seed + 1))
    tr = dataset.load_split(data, "train")
    va = dataset.load_split(data, "val")
    keys = train_lib.BATCH_KEYS if tc.stage == "dynamics" else train_backbone.FRAME_KEYS
    if tc.stage == "backbone" and tr.crops is None:
        raise SystemExit(f"--stage backbone: {data} has no crops (built with --no-render); make a set with "
                         f"`python -m experiments.make_data --out DIR --crop {cfg.crop_size}`")
    tr_arrays = {k: getattr(tr, k) for k in keys}
    va_arrays = {k: getattr(va, k) for k in keys}
    if args.max_windows:
        tr_arrays = {k: v[: args.max_windows] for k, v in tr_arrays.items()}
    print(json.dumps({"model": cfg.to_dict(), "train": dataclasses.asdict(tc), "data": str(data),
                      "init": str(args.init) if args.init else None, "backbone": args.backbone,
                      "n_train": int(tr_arrays["q_cam"].shape[0]), "n_val": int(va_arrays["q_cam"].shape[0]),
                      "devices": [str(d) for d in jax.devices()]}, indent=1))
    run = train_lib.train if tc.stage == "dynamics" else train_backbone.train
    kw = {"params": params, "init_dir": args.init, "resume": args.resume, "time_limit_s": args.time_limit}
    run(cfg, tc, tr_arrays, va_arrays, args.out, **kw)


if __name__ == "__main__":
    main()
