"""Settings that depend on where a run happens: the joint optimisation's budget."""

from __future__ import annotations

import pytest

from colporf import ColporfError
from colporf.config import CPU_ITERS, CUDA_ITERS, RefineConfig, apply_overrides, joint_budget


def test_the_joint_budget_is_the_devices_unless_set():
    conf = RefineConfig()
    assert conf.iters is None
    assert joint_budget(conf, "cuda") == CUDA_ITERS == 5000  # the paper's curves are flat after 5k
    assert joint_budget(conf, "cpu") == 0  # after the feature stage: measured not to pay on CPU
    conf.features.bundle_adjust = False  # --no-feature-stage: the joint stage is the only refinement
    assert joint_budget(conf, "cpu") == CPU_ITERS == 500
    conf.iters = 0
    assert joint_budget(conf, "cuda") == 0  # an explicit budget wins everywhere
    assert joint_budget(apply_overrides(RefineConfig(), ["iters=7"]), "cpu") == 7  # --set types an unset optional


def test_a_bad_budget_is_one_clear_error():
    with pytest.raises(ColporfError, match=r"'abc' is not a valid int"):
        apply_overrides(RefineConfig(), ["iters=abc"])
    with pytest.raises(ColporfError, match=r"iters"):
        apply_overrides(RefineConfig(), ["iters=-1"])
