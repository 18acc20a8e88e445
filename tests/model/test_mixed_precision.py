"""Mixed precision that is safe. Under autocast (``trainer.precision=bf16-mixed``) the
pose solver, the SE(3) composition, the warp, the pose heads, the TIU and the losses run in
float32 (dvlo4d/model/precision.py), and a training step of every recipe gives finite losses
and gradients close to float32's."""

from __future__ import annotations

import pytest
import torch

from dvlo4d.config import load_config, to_dict
from dvlo4d.data.clip_batch import ClipBatch
from dvlo4d.model import pose_solver
from dvlo4d.model.precision import compose_pose, float32_region
from dvlo4d.model.refinement import warp_points
from dvlo4d.training.lit import DVLO4DModule
from dvlo4d.training.losses import PoseLoss
from tests.helpers.batches import clip_batch
from tests.helpers.network import street_inputs
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import RecordSteps, tiny_overrides

EXP = REPO / "conf" / "experiment"
BF16 = dict(device_type="cpu", dtype=torch.bfloat16)


def test_autocast_is_on_in_these_tests_and_lowers_a_linear_layer():
    with torch.autocast(**BF16):
        assert torch.nn.Linear(3, 3)(torch.randn(2, 3)).dtype == torch.bfloat16


def test_geometry_runs_in_float32_under_bf16_autocast(monkeypatch):
    seen = []
    solve = torch.linalg.solve

    def spy(H, g):
        seen.append((H.dtype, g.dtype, torch.is_autocast_enabled("cpu")))
        return solve(H, g)

    monkeypatch.setattr(torch.linalg, "solve", spy)
    g = torch.Generator().manual_seed(0)
    p = torch.randn(2, 50, 3, generator=g) * 20
    y = p + torch.tensor([0.5, 0.0, 0.0])
    w = torch.softmax(torch.randn(2, 50, generator=g), 1)
    q = torch.nn.functional.normalize(torch.randn(2, 4, generator=g), dim=-1)
    t = torch.randn(2, 3, generator=g)
    with torch.autocast(**BF16):
        dq, dt = pose_solver.weighted_point_to_point(p.bfloat16(), y.bfloat16(), w.bfloat16(), 1e-3)
        moved = warp_points(p.view(2, 5, 10, 3), q.bfloat16(), t)
        q2, t2 = compose_pose(q.bfloat16(), t.bfloat16(), q, t)
        loss = PoseLoss()(q, t, q.bfloat16(), t.bfloat16())
    assert seen == [(torch.float32, torch.float32, False)]  # the normal equations: float32, autocast off
    assert {x.dtype for x in (dq, dt, moved, q2, t2, loss)} == {torch.float32}
    # a float64 input stays float64 (only half precision is lifted)
    assert float32_region(lambda a: a)(torch.zeros(1, dtype=torch.float64)).dtype == torch.float64


def _batch(B: int, H: int, W: int, h: int, w: int) -> ClipBatch:
    prev, cur = street_inputs(B, H, W, h, w)
    rel = torch.eye(4).repeat(B, 1, 1, 1)
    rel[..., 0, 3] = 0.8  # the second scan is 0.8 m further along x
    return clip_batch(
        B,
        1,
        grids=torch.stack([prev.grid, cur.grid], 1),
        images=torch.stack([prev.image, cur.image], 1),
        lidar_to_image=torch.stack([prev.lidar_to_image, cur.lidar_to_image], 1),
        image_size=prev.image_size,
        rel_poses=rel,
    )


def _loss_and_grads(module: DVLO4DModule, batch: ClipBatch, bf16: bool) -> tuple[torch.Tensor, torch.Tensor]:
    module.zero_grad(set_to_none=True)
    with torch.autocast(**BF16, enabled=bf16):
        loss, _, _ = module.run_sub_clip(batch, 0, 1, module.net.init_memory(batch.clips))
    loss.backward()
    grads = torch.cat([p.grad.flatten() for p in module.parameters() if p.grad is not None])
    return loss.detach(), grads


# (config, overrides, input size): the paper network runs on a reduced input to keep the step cheap
RECIPES = {
    "tiny": ("tiny.yaml", [], (2, 16, 256, 64, 192)),
    "demo": ("demo.yaml", [], (2, 16, 256, 64, 192)),
    "paper": ("kitti_paper.yaml", [], (1, 32, 450, 96, 320)),
}


@pytest.mark.slow
@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_a_bf16_training_step_of_every_recipe_is_finite_and_close_to_float32(recipe, one_thread):
    path, extra, shape = RECIPES[recipe]
    # untrained identity heads would make every loss the same constant: start them live
    cfg = load_config(EXP / path, [*extra, "model.pose_init=default", "model.head_dropout=0.0"])
    torch.manual_seed(0)
    module = DVLO4DModule(to_dict(cfg)).eval()  # eval: BatchNorm statistics and grouping fixed
    batch = _batch(*shape)
    loss32, grad32 = _loss_and_grads(module, batch, bf16=False)
    loss16, grad16 = _loss_and_grads(module, batch, bf16=True)
    assert loss16.dtype == torch.float32 and torch.isfinite(loss16) and torch.isfinite(grad16).all()
    assert abs(float(loss16 - loss32)) <= 0.05 * abs(float(loss32)) + 0.02, (float(loss32), float(loss16))
    cosine = torch.nn.functional.cosine_similarity(grad32, grad16, dim=0)
    assert cosine > 0.9, float(cosine)


@pytest.mark.slow
def test_bf16_mixed_trains_the_demo_recipe_for_five_steps(tiny_world, tmp_path):
    from dvlo4d.training.train import fit

    cfg = load_config(
        EXP / "demo.yaml",
        tiny_overrides(
            tiny_world,
            tmp_path,
            **{
                "trainer.precision": "bf16-mixed",
                "trainer.accelerator": "cpu",
                "trainer.limit_train_batches": 3,
                "trainer.check_val_every_n_epoch": 100,
                "data.cache_mb": 0,
                "trainer.cpu_threads": 1,
            },
        ),
    )
    steps = RecordSteps()
    trainer, _ = fit(cfg, [steps])
    assert trainer.global_step == 6 >= 5  # 3 batches x 2 sub-clips
    assert len(steps.losses) == 3 and all(torch.isfinite(torch.tensor(steps.losses)))
    assert trainer.precision == "bf16-mixed"
