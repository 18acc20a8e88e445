"""The parts of the training step that are pure functions: which pairs make each optimizer
step, the one memory-reset rule, the NaN guard's count and limit, the validation's console line."""

from __future__ import annotations

import logging
import math
import types

import pytest
import torch

from dvlo4d.data.batch_plan import BatchPlan
from dvlo4d.data.config import DataConfig
from dvlo4d.model.predict import chunk_memory
from dvlo4d.training.optimizer_step import NonfiniteGuard, backward_sync, gradient_norm
from dvlo4d.training.schedule import batch_plan, steps_per_batch
from dvlo4d.training.sub_clips import SubClip, sub_clip_groups
from dvlo4d.training.validation_report import validation_line


def test_sub_clip_groups_of_a_clip_that_no_size_divides():
    groups = sub_clip_groups(10, 3, 2)
    assert groups == [[SubClip(0, 3), SubClip(3, 6)], [SubClip(6, 9), SubClip(9, 10)]]
    assert sub_clip_groups(4, 2) == [[SubClip(0, 2)], [SubClip(2, 4)]]
    assert sub_clip_groups(5, 8, 3) == [[SubClip(0, 5)]]  # T_s longer than the clip: one sub-clip


@pytest.mark.parametrize("pairs", [1, 2, 7, 12, 60])
@pytest.mark.parametrize("sub_clip_len", [1, 3, 4, 60])
@pytest.mark.parametrize("per_step", [1, 2, 5])
def test_sub_clip_groups_cover_every_pair_once_in_order(pairs, sub_clip_len, per_step):
    groups = sub_clip_groups(pairs, sub_clip_len, per_step)
    walked = [i for group in groups for sub in group for i in range(sub.start, sub.stop)]
    assert walked == list(range(pairs))
    assert all(sub.stop - sub.start == sub_clip_len for group in groups for sub in group[:-1])
    assert all(len(group) == per_step for group in groups[:-1]) and 1 <= len(groups[-1]) <= per_step
    # the schedule's independent count of optimizer steps per batch agrees
    assert len(groups) == steps_per_batch(pairs, sub_clip_len, per_step)


def test_sub_clip_groups_refuse_empty_sizes():
    for args in ((0, 3, 1), (4, 0, 1), (4, 2, 0)):
        with pytest.raises(ValueError, match="must be >= 1"):
            sub_clip_groups(*args)


class _Net:
    def __init__(self):
        self.made = 0

    def init_memory(self, batch_size, device=None):
        self.made += 1
        return ("empty", batch_size, device)


def test_chunk_memory_empties_at_a_clip_start_and_carries_otherwise():
    net, carried = _Net(), ("carried",)
    assert chunk_memory(net, carried, True, 2, "cpu") == ("empty", 2, "cpu")
    assert chunk_memory(net, carried, False, 2, "cpu") is carried
    assert chunk_memory(net, None, False, 3, "cpu") == ("empty", 3, "cpu")  # nothing to carry
    assert net.made == 2


def test_nonfinite_guard_counts_warns_and_stops_at_its_limit(caplog):
    guard = NonfiniteGuard(limit=3, count=1)  # one skipped before a resume
    with caplog.at_level(logging.WARNING):
        guard.skip("loss", ["00/000000"])
    assert guard.count == 2 and "non-finite loss in a sub-clip of clips ['00/000000']" in caplog.text
    with pytest.raises(
        FloatingPointError, match=r"3 non-finite training steps \(limit trainer.max_nonfinite_steps=3\)"
    ):
        guard.skip("gradient", ["00/000004"])
    unlimited = NonfiniteGuard(limit=0)
    for _ in range(50):
        unlimited.skip("loss", [])
    assert unlimited.count == 50


def test_gradient_norm_is_the_norm_of_all_gradients_unscaled():
    a, b, c = (torch.nn.Parameter(torch.zeros(n)) for n in (2, 3, 1))
    a.grad, b.grad = torch.tensor([3.0, 0.0]), torch.tensor([0.0, 4.0, 12.0])  # c has no gradient
    assert gradient_norm([a, b, c], None, torch.device("cpu")).item() == pytest.approx(13.0)

    class Scaler:
        def get_scale(self):
            return 4.0

    assert gradient_norm([a, b, c], Scaler(), torch.device("cpu")).item() == pytest.approx(13.0 / 4)
    assert gradient_norm([c], None, torch.device("cpu")).item() == 0.0


def test_backward_sync_blocks_the_all_reduce_except_at_the_last_backward():
    entered = []

    class Strategy:
        def block_backward_sync(self):
            import contextlib

            @contextlib.contextmanager
            def block():
                entered.append(True)
                yield

            return block()

    with backward_sync(Strategy(), last=False):
        pass
    with backward_sync(Strategy(), last=True), backward_sync(object(), last=False):
        pass
    assert entered == [True]


def test_validation_line_names_the_step_batch_and_every_sequence():
    results = {
        "t_rel/07": torch.tensor(2.25),
        "t_rel/08": torch.tensor(4.75),
        "t_rel_mean": torch.tensor(3.5),
        "r_rel_mean": torch.tensor(1.25),
        "rpe_t_mean": torch.tensor(0.0421),
        "rpe_r_mean": torch.tensor(0.1),
    }
    assert validation_line(results, 12, 6, 0) == (
        "validation at step 12 (batch 6, epoch 0): mean t_rel 3.50 % (07: 2.2, 08: 4.8), "
        "mean r_rel 1.25 deg/100 m; RPE per pair 0.042 m, 0.100 deg"
    )
    short = dict(results, **{"t_rel_mean": torch.tensor(math.nan)})
    assert "mean t_rel nan % (07: 2.2, 08: 4.8), mean r_rel 1.25 deg/100 m (no 100 m segment);" in validation_line(
        short, 1, 1, 0
    )


def test_the_module_and_the_schedule_take_the_datamodules_batch_plan():
    data = DataConfig(batch_size=2, global_batch_size=8)
    planned = BatchPlan(per_rank=1, accumulation=1, world_size=1)  # not what data says: must be taken as is
    trainer = types.SimpleNamespace(datamodule=types.SimpleNamespace(batch_plan=planned), world_size=4)
    assert batch_plan(trainer, data) is planned
    # without a datamodule (plain loaders) the plan of the data section on the trainer's world
    assert batch_plan(types.SimpleNamespace(datamodule=None, world_size=4), data) == BatchPlan(2, 1, 4)
    assert batch_plan(None, data) == BatchPlan(2, 4, 1)
