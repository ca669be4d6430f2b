"""One complete model from two training stages: the dynamics networks of one checkpoint and the
backbone of another (e.g. a longer dynamics run and a backbone run started from an older one).

    python scripts/combine_checkpoints.py DYNAMICS_CKPT BACKBONE_CKPT OUT

Both must share the window and the backbone config (checked); OUT gets the dynamics
checkpoint's config with the backbone checkpoint's backbone, and a training.json that says
which parts were trained and where they came from.
"""

import json
import sys
from pathlib import Path

from dnd_jax import checkpoint as ckpt_lib
from dnd_jax import train as train_lib


def main(argv=None) -> None:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 3:
        raise SystemExit(__doc__)
    dyn_dir, bb_dir, out = (Path(a) for a in args)
    p_dyn, c_dyn = ckpt_lib.load(dyn_dir)
    p_bb, c_bb = ckpt_lib.load(bb_dir)
    if c_dyn.net.backbone != c_bb.net.backbone:
        raise SystemExit(f"backbone configs differ: {dyn_dir} has {c_dyn.net.backbone}, {bb_dir} has {c_bb.net.backbone}")
    params = dict(p_dyn) | {"backbone": p_bb["backbone"]}
    trained = (train_lib.trained_parts(dyn_dir) - {"backbone"}) | ({"backbone"} & train_lib.trained_parts(bb_dir))
    ckpt_lib.save(out, params, c_dyn)
    info = {"trained": sorted(trained), "combined_from": {"dynamics": str(dyn_dir), "backbone": str(bb_dir)},
            "dynamics_info": train_lib.read_training_info(dyn_dir), "backbone_info": train_lib.read_training_info(bb_dir)}
    (out / train_lib.TRAINING_INFO).write_text(json.dumps(info, indent=1))
    print(f"written {out}: trained parts {sorted(trained)}")


if __name__ == "__main__":
    main()
