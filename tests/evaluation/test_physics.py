"""Foot skating, penetration and floating on hand-built motions."""

from __future__ import annotations

import numpy as np
import pytest

from bmocap_jax.evaluation import physics
from bmocap_jax.skeleton import topology as topo

T = 21  # 20 steps at 20 fps


def _standing(height: float = 0.02) -> np.ndarray:
    """A body whose lowest joints are the four foot joints at `height`, the rest higher up."""
    j = np.zeros((T, 22, 3), np.float32)
    j[:, :, 1] = 1.0
    for k, idx in enumerate(topo.FOOT_JOINTS):
        j[:, idx] = [0.1 * k, height, 0.0]
    return j


def test_planted_feet_do_not_skate():
    out = physics.summarize(physics.physics_metrics(_standing()))
    assert out["foot_skating"] == 0.0
    assert out["contact_steps"] == 4 * (T - 1)
    assert out["penetration"] == 0.0
    assert out["floating"] == pytest.approx(0.02, abs=1e-6)


def test_sliding_foot_skates_by_both_contact_rules():
    j = _standing()
    left_toe = topo.FOOT_JOINTS[1]
    j[:, left_toe, 0] += (
        np.arange(T) * 0.04
    )  # 4 cm per frame = 0.8 m/s > 0.5 m/s, squared 0.0016 < 0.002
    per_clip = physics.physics_metrics(j)
    assert float(per_clip["foot_skating"][0]) == pytest.approx(
        0.25
    )  # 1 of 4 foot joints, every step
    assert float(per_clip["contact_slide_speed"][0]) == pytest.approx(0.8 / 4, rel=1e-5)
    hml = physics.physics_metrics(j, contact="humanml3d")
    assert float(hml["foot_skating"][0]) == pytest.approx(0.25)
    # Slower than the threshold: 1 cm per frame = 0.2 m/s, no skating.
    j2 = _standing()
    j2[:, left_toe, 2] += np.arange(T) * 0.01
    assert float(physics.physics_metrics(j2)["foot_skating"][0]) == 0.0


def test_lifted_foot_is_not_in_contact():
    j = _standing()
    j[:, topo.FOOT_JOINTS[0], 1] = 0.3  # left ankle raised (swing): not a contact by height
    j[:, topo.FOOT_JOINTS[0], 0] += np.arange(T) * 0.05
    out = physics.physics_metrics(j)
    assert int(out["contact_steps"][0]) == 3 * (T - 1)
    assert float(out["foot_skating"][0]) == 0.0
    # By the HumanML3D rule it moves 5 cm per frame (0.0025 m^2 > 0.002): not a contact either.
    assert int(physics.physics_metrics(j, contact="humanml3d")["contact_steps"][0]) == 3 * (T - 1)


def test_foot_under_floor_penetrates_and_masks_apply():
    j = _standing(height=0.0)
    j[10:, topo.FOOT_JOINTS[2], 1] = -0.03  # right ankle 3 cm under the floor from frame 10
    out = physics.physics_metrics(j)
    assert float(out["penetration"][0]) == pytest.approx(0.03 * 11 / T, rel=1e-5)
    assert float(out["max_penetration"][0]) == pytest.approx(0.03, rel=1e-5)
    mask = np.arange(T) < 10  # only the frames above ground are valid
    masked = physics.physics_metrics(j, mask=mask)
    assert float(masked["penetration"][0]) == 0.0
    assert int(masked["contact_steps"][0]) == 4 * 9


def test_floating_with_tolerance_and_batch():
    a = _standing(height=0.2)
    b = _standing(height=0.0)
    out = physics.physics_metrics(np.stack([a, b]), float_tolerance=0.05)
    np.testing.assert_allclose(np.asarray(out["floating"]), [0.15, 0.0], atol=1e-6)
    summary = physics.summarize(out)
    assert summary["floating"] == pytest.approx(0.075, abs=1e-6)
    # The floating body has no contact; pooled skating counts only the grounded one.
    assert summary["contact_steps"] == 4 * (T - 1)


def test_clip_set_metrics_pads_and_masks_clips_of_any_length():
    sliding = _standing()
    sliding[:, topo.FOOT_JOINTS[1], 0] += np.arange(T) * 0.04  # 1 of 4 feet skates every step
    short = _standing(height=-0.01)[:7]  # 1 cm under the floor, 7 frames
    out = physics.clip_set_metrics([sliding, short])
    # per-clip means: skating (0.25 + 0) / 2; pooled over 80 + 24 contact steps: 20 / 104
    assert out["foot_skating"] == pytest.approx(0.125)
    assert out["foot_skating_pooled"] == pytest.approx(20 / 104)
    assert out["contact_steps"] == 4 * (T - 1) + 4 * 6
    assert out["penetration"] == pytest.approx(0.005, abs=1e-6)  # (0 + 0.01) / 2
    assert out["floating"] == pytest.approx(0.01, abs=1e-6)  # (0.02 + 0) / 2
    table = physics.compare_sets(out, {**out, "floating": 0.03})
    assert table["floating"]["ratio"] == pytest.approx(3.0)
    assert table["foot_skating"]["ratio"] == pytest.approx(1.0)
    text = physics.format_comparison(table)
    assert "| floating |" in text and "| no |" in text
