"""``evaluate.foot_forces`` / ``stance_force_ratio`` on a hand-made walk (no model needed)."""

import numpy as np
import pytest

from dnd_jax import constants as C
from dnd_jax import evaluate as ev


def _seq():
    T, nc = 4, len(C.CONTACT_SITES)
    f = np.zeros((T, nc, 3))
    r = np.zeros((T, nc, 3))
    lt, rt, lh, rh = (C.CONTACT_SITES.index(n) for n in ("L_toe", "R_toe", "L_heel", "R_heel"))
    f[:, lt, 2], f[:, lh, 2] = 100.0, 50.0    # λ under the left foot: 150 N every frame
    r[:, lh, 2] = [600.0, 600.0, 0.0, 0.0]    # the reaction adds 600 N while it stands
    f[:, rt, 2] = 10.0
    lab = np.zeros((T, nc), bool)
    lab[:2, lh] = True                         # left foot in stance for frames 0–1
    lab[2:, rt] = True                         # right foot for frames 2–3
    return {"force_world": f, "constraint_force_world": r, "contacts_gt": lab, "weight_N": 750.0}


def test_foot_forces_and_stance_ratio_by_hand():
    s = _seq()
    net, tot = ev.foot_forces(s, "network"), ev.foot_forces(s, "total")
    np.testing.assert_allclose(net["left"], 150.0)
    np.testing.assert_allclose(tot["left"], [750.0, 750.0, 150.0, 150.0])
    np.testing.assert_allclose(tot["right"], 10.0)
    assert ev.stance_force_ratio(s, "total") == pytest.approx({"left": 1.0, "right": 10.0 / 750.0})
    assert ev.stance_force_ratio(s, "network") == pytest.approx({"left": 0.2, "right": 10.0 / 750.0})
    with pytest.raises(ValueError, match="which"):
        ev.foot_forces(s, "both")
