"""model.common.command_l1, the one plan loss of the built-in planners."""

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from model.common import command_l1


@settings(max_examples=40, deadline=None)
@given(b=st.integers(1, 6), c=st.integers(1, 4), t=st.integers(1, 6), seed=st.integers(0, 2**16))
def test_command_l1_is_the_mean_l1_of_the_recorded_commands_plan_over_recorded_steps(b, c, t, seed):
    rng = np.random.default_rng(seed)
    plans = rng.normal(size=(b, c, t, 2))
    cmd = rng.integers(0, c, b)
    fut = rng.normal(size=(b, t, 2))
    mask = (rng.random((b, t)) > 0.3).astype(float)
    got = command_l1(*(torch.from_numpy(a) for a in (plans, cmd, fut, mask)))
    per_step = [np.abs(plans[i, cmd[i], j] - fut[i, j]).sum() for i in range(b) for j in range(t) if mask[i, j]]
    want = sum(per_step) / max(len(per_step), 1)
    assert abs(float(got) - want) < 1e-12


def test_command_l1_ignores_the_other_commands_and_the_masked_steps():
    plans = torch.zeros(1, 3, 2, 2)
    plans[0, 0] = 100.0                        # not the recorded command
    plans[0, 1, 1] = 50.0                      # the recorded command's masked step
    fut = torch.ones(1, 2, 2)
    loss = command_l1(plans, torch.tensor([1]), fut, torch.tensor([[1.0, 0.0]]))
    assert float(loss) == 2.0                  # |0 - 1| + |0 - 1| on the one recorded step
    assert float(command_l1(plans, torch.tensor([1]), fut, torch.zeros(1, 2))) == 0.0
