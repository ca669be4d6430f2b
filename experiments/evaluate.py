"""``python -m experiments.evaluate``: the paper's tables on the test split (clips never trained on).

    python -m experiments.evaluate --data DIR --checkpoint runs/dnd/best \
        [--accnet runs/accnet/best] [--velnet runs/velnet/best] [--no-ifc runs/noifc/best] \
        [--no-pct runs/nopct/best] [--no-attentive-pd runs/nopd/best] \
        [--input auto|noisy-gt|backbone|both] [--backbone CKPT] [--noise authors|mediapipe] --out results/

Inputs (``dnd_jax.evaluate`` module docstring): ``noisy-gt`` feeds every model the ground truth
with a fixed draw of the training noise (``--noise``); ``backbone`` feeds them the kinematic
backbone's output on the test crops (the backbone of ``--backbone``, default ``--checkpoint``);
``both`` writes both sets of tables; ``auto`` (default) is ``both`` when the split has crops of the
backbone's size and that backbone was trained (its checkpoint's training.json), else ``noisy-gt``.

Writes results.json, results.md (tables a–c per input) and contact_forces.png (main Fig. 3,
from the D&D run on the first input) into --out.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dnd_jax import checkpoint as ckpt_lib
from dnd_jax import evaluate as ev

NAMES = {"accnet": "AccNet", "velnet": "VelNet", "no_ifc": "w/o IFC", "no_pct": "w/o PCT",
         "no_attentive_pd": "w/o attentive PD"}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="a make_data folder")
    p.add_argument("--checkpoint", type=Path, required=True, help="the D&D checkpoint folder")
    for name in ("accnet", "velnet", "no-ifc", "no-pct", "no-attentive-pd"):
        p.add_argument(f"--{name}", type=Path, default=None, help=f"checkpoint of the {name} model")
    p.add_argument("--split", default="test")
    p.add_argument("--open-window", type=float, default=1.0, help="open-loop window, s (supplement §G: 10)")
    p.add_argument("--input", choices=("auto", "noisy-gt", "backbone", "both"), default="auto",
                   help="what the models are fed (module docstring)")
    p.add_argument("--backbone", type=Path, default=None, help="checkpoint whose backbone makes the backbone "
                                                               "input (default --checkpoint)")
    p.add_argument("--noise", choices=("authors", "mediapipe"), default="authors", help="noise of the noisy-gt input")
    p.add_argument("--out", type=Path, default=Path("results"))
    return p


def main(argv=None) -> None:
    args = parser().parse_args(argv)
    from dnd_jax import jaxcache

    jaxcache.enable()
    from dnd_jax import train as train_lib
    from dnd_jax.data import dataset

    ws = dataset.load_split(args.data, args.split)
    tc = train_lib.TrainConfig(noise=args.noise)
    params, cfg = ckpt_lib.load(args.checkpoint)
    bb_dir = args.backbone or args.checkpoint
    bb_params, bb_cfg = (params, cfg) if args.backbone is None else ckpt_lib.load(bb_dir)
    ok, why = ev.backbone_available(ws, bb_cfg, bb_dir)
    inputs = {"auto": ["noisy-gt"] + (["backbone"] if ok else []), "noisy-gt": ["noisy-gt"],
              "backbone": ["backbone"], "both": ["noisy-gt", "backbone"]}[args.input]
    if "backbone" in inputs and not ok:
        if ws.crops is None or ws.crops.shape[-2] != bb_cfg.crop_size:
            raise SystemExit(f"--input {args.input}: {why}")
        print(f"warning: {why}; evaluating it anyway (--input {args.input})")
    if args.input == "auto" and not ok:
        print(f"backbone input skipped: {why}")
    others = {label: ckpt_lib.load(getattr(args, attr)) for attr, label in NAMES.items()
              if getattr(args, attr) is not None}
    results = {"split": args.split, "data": str(args.data), "n_windows": len(ws), "open_window_s": args.open_window,
               "inputs": inputs, "noise": args.noise, "backbone_checkpoint": str(bb_dir) if "backbone" in inputs
               else None}
    walk = None
    for name in inputs:
        kin = ev.noisy_gt_input(ws, tc) if name == "noisy-gt" else ev.backbone_input(bb_params, bb_cfg, ws)
        rows = {ev.KIN_ROW[name]: ev.kinematic_input_row(ws, tc, args.open_window, kin=kin)}
        rows["D&D"], kept = ev.model_row(params, cfg, ws, tc, args.open_window, keep_outputs=True, kin=kin)
        for label, (pp, cc) in others.items():
            rows[label] = ev.model_row(pp, cc, ws, tc, args.open_window, kin=kin)
        results["rows" if name == "noisy-gt" else "rows_backbone"] = rows
        if walk is None:
            walk = next((k for k in kept if "07_01" in k["clip"]), kept[0])
            results["force_input"] = name
    args.out.mkdir(parents=True, exist_ok=True)
    ev.plot_contact_forces(walk, args.out / "contact_forces.png")
    results |= {"stance_force_over_weight": ev.stance_force_ratio(walk, "total"),
                "stance_force_over_weight_network": ev.stance_force_ratio(walk, "network"),
                "force_clip": walk["clip"]}
    ev.write_report(results, args.out)
    print((args.out / "results.md").read_text())
    print("stance force / body weight (λ + reaction):", results["stance_force_over_weight"],
          "(λ only):", results["stance_force_over_weight_network"])


if __name__ == "__main__":
    main()
