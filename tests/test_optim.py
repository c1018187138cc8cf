"""FusedAdamW against torch.optim.AdamW(fused=True): the same numbers, the same state dicts."""

from __future__ import annotations

import io

import pytest
import torch

from m3tr.training.config import TrainConfig
from m3tr.training.optim import FusedAdamW
from m3tr.training.trainer import build_optimizer, lr_factor

CFG = TrainConfig(lr=3e-3, weight_decay=0.05, backbone_lr_mult=0.25, backbone_prefixes=("0.",),
                  warmup_steps=3, warmup_start_factor=0.2, min_lr_ratio=0.05)
TOTAL_STEPS = 12


def _model() -> torch.nn.Module:
    torch.manual_seed(0)  # "0." (the first layer) is the backbone group
    return torch.nn.Sequential(torch.nn.Linear(5, 12), torch.nn.Tanh(), torch.nn.Linear(12, 3))


def _optimizer(model: torch.nn.Module, kind: str) -> torch.optim.Optimizer:
    opt = build_optimizer(model, CFG, torch.device("cpu"), torch_optim=kind == "torch")
    assert isinstance(opt, FusedAdamW) == (kind == "ours")
    return opt


def _batch(step: int) -> torch.Tensor:
    return torch.randn(16, 5, generator=torch.Generator().manual_seed(step))


def _saved(obj: dict) -> dict:
    """``obj`` through torch.save and torch.load, as a checkpoint goes."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


def _train(first: str, second: str, resume_at: int = 5):
    """``TOTAL_STEPS`` steps with the trainer's schedule; at ``resume_at`` the model, optimizer
    and scheduler are saved and the rest runs from the saved state with a new optimizer."""
    model = _model()
    opt = _optimizer(model, first)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, TOTAL_STEPS, CFG))
    for step in range(TOTAL_STEPS):
        if step == resume_at:
            state = _saved({"model": model.state_dict(), "optimizer": opt.state_dict(),
                            "scheduler": sched.state_dict()})
            model = _model()
            model.load_state_dict(state["model"])
            opt = _optimizer(model, second)
            sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, TOTAL_STEPS, CFG))
            opt.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
        model(_batch(step)).square().mean().backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5)
        opt.step()
        opt.zero_grad(set_to_none=True)
        sched.step()
    return model, opt


def _assert_bitwise(a: tuple, b: tuple) -> None:
    (model_a, opt_a), (model_b, opt_b) = a, b
    for (name, x), y in zip(model_a.state_dict().items(), model_b.state_dict().values()):
        assert torch.equal(x, y), name
    state_a, state_b = opt_a.state_dict(), opt_b.state_dict()
    assert state_a["state"].keys() == state_b["state"].keys()
    for i, s in state_a["state"].items():
        assert s.keys() == state_b["state"][i].keys() == {"step", "exp_avg", "exp_avg_sq"}
        for k in s:
            assert s[k].dtype == state_b["state"][i][k].dtype and torch.equal(s[k], state_b["state"][i][k]), (i, k)
    assert state_a["param_groups"] == state_b["param_groups"]


@pytest.mark.parametrize("first, second", [("ours", "ours"), ("ours", "torch"), ("torch", "ours")])
def test_the_optimizer_is_torchs_fused_adamw_bitwise_through_a_schedule_and_a_resume(first, second):
    """Two groups (lr and lr x 0.25, weight decay), warm-up + cosine, clipping, a resume from a
    saved state in the middle, in either direction between the optimizers: parameters, moments,
    steps and groups equal torch.optim.AdamW(fused=True)'s exactly."""
    reference = _train("torch", "torch")
    result = _train(first, second)
    _assert_bitwise(result, reference)
    groups = result[1].param_groups
    assert [len(g["params"]) for g in groups] == [2, 2] and groups[1]["lr"] == pytest.approx(groups[0]["lr"] * 0.25)
    assert groups[0]["lr"] != CFG.lr  # the schedule moved it
    start = _model().state_dict()
    assert all(not torch.equal(x, start[k]) for k, x in result[0].state_dict().items())


def test_state_dicts_have_torchs_format():
    """The same keys, group options and state entries (float32 step tensors) as torch's."""
    ours, theirs = _train("ours", "ours", resume_at=0), _train("torch", "torch", resume_at=0)
    a, b = ours[1].state_dict(), theirs[1].state_dict()
    assert list(a) == list(b) == ["state", "param_groups"]
    assert [list(g) for g in a["param_groups"]] == [list(g) for g in b["param_groups"]]
    assert a["param_groups"][0]["fused"] is True and a["param_groups"][1]["params"] == [2, 3]
    assert [list(s) for s in a["state"].values()] == [list(s) for s in b["state"].values()]
    assert a["state"][0]["step"].dtype == torch.float32 and float(a["state"][0]["step"]) == TOTAL_STEPS


@pytest.mark.parametrize("unscale_first", [True, False])
def test_the_grad_scaler_drives_it_as_torchs(unscale_first):
    """With a GradScaler (on the CPU here), an inf gradient skips the step and its count, the
    scale reaches the kernel, and the numbers are torch's fused AdamW's."""
    results = []
    for kind in ("torch", "ours"):
        model = _model()
        opt = _optimizer(model, kind)
        scaler = torch.amp.GradScaler("cpu", init_scale=2.0**10)
        for step in range(5):
            loss = model(_batch(step)).square().mean() * (float("inf") if step == 2 else 1.0)
            scaler.scale(loss).backward()
            if unscale_first:
                scaler.unscale_(opt)
            scaler.step(opt)
            scaler.update()
            opt.zero_grad(set_to_none=True)
        results.append((model, opt, scaler.get_scale()))
    (model_a, opt_a, scale_a), (model_b, opt_b, scale_b) = results
    _assert_bitwise((model_a, opt_a), (model_b, opt_b))
    assert scale_a == scale_b == 2.0**9
    assert float(opt_b.state_dict()["state"][0]["step"]) == 4


def test_zero_grad_and_unsupported_states():
    model = _model()
    opt = _optimizer(model, "ours")
    model(_batch(0)).sum().backward()
    opt.zero_grad(set_to_none=False)
    assert all(p.grad is not None and not p.grad.any() for p in model.parameters())
    opt.zero_grad()
    assert all(p.grad is None for p in model.parameters())
    amsgrad = torch.optim.AdamW(model.parameters(), amsgrad=True).state_dict()
    with pytest.raises(ValueError, match="number of parameter groups"):
        opt.load_state_dict(amsgrad)
    one_group = FusedAdamW(model.parameters())
    with pytest.raises(ValueError, match="amsgrad=True is not supported"):
        one_group.load_state_dict(amsgrad)
    with pytest.raises(ValueError, match="more than once"):
        FusedAdamW([{"params": list(model.parameters())}, {"params": [next(model.parameters())]}])
