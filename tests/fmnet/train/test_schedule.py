"""Learning-rate schedules: warm-up, cosine, step, constant; the LambdaLR state round trip."""

from __future__ import annotations

import pytest
import torch

from fmnet.train import StageConfig, lr_factor, scheduler_from_stage


class TestLrFactor:
    def test_warmup_is_linear(self):
        s = StageConfig(steps=100, warmup=10, schedule="constant")
        got = [lr_factor(i, s) for i in range(12)]
        assert got[:10] == pytest.approx([(i + 1) / 10 for i in range(10)]) and got[10:] == [1.0, 1.0], got

    def test_cosine_ends_at_min_ratio(self):
        s = StageConfig(steps=50, warmup=0, schedule="cosine", min_lr_ratio=0.1)
        f = [lr_factor(i, s) for i in range(50)]
        assert f[0] == pytest.approx(1.0) and f[-1] == pytest.approx(0.1), (f[0], f[-1])
        assert all(a >= b for a, b in zip(f, f[1:])), "cosine decay must not increase"

    def test_step(self):
        s = StageConfig(steps=100, warmup=0, schedule="step", step_every=10, gamma=0.5)
        assert [lr_factor(i, s) for i in (0, 9, 10, 25)] == [1.0, 1.0, 0.5, 0.25]


class TestSchedulerFromStage:
    def test_state_round_trip(self):
        s = StageConfig(steps=20, warmup=5, schedule="cosine")
        p = torch.nn.Parameter(torch.zeros(1))
        opt = torch.optim.Adam([p], lr=1e-3)
        sched = scheduler_from_stage(opt, s)
        for _ in range(7):
            opt.step()
            sched.step()
        opt2 = torch.optim.Adam([p], lr=1e-3)
        sched2 = scheduler_from_stage(opt2, s)
        sched2.load_state_dict(sched.state_dict())
        opt2.param_groups[0]["lr"] = sched2.get_last_lr()[0]
        assert opt2.param_groups[0]["lr"] == pytest.approx(1e-3 * lr_factor(7, s)), "restored LR differs"
