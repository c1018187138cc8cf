"""AdamW on torch's fused kernel, without the import of ``torch._dynamo`` that
``torch.optim`` makes on its first call.

``torch.optim.Optimizer`` wraps ``add_param_group``, ``state_dict``, ``load_state_dict`` and
``zero_grad`` in ``torch._disable_dynamo``, and ``Adam.step`` in
``_use_grad_for_differentiable`` and ``_disable_dynamo_if_unsupported``; each imports
``torch._dynamo`` when first called, which costs a training process seconds of start-up
(``docs/performance.md``) although nothing in m3tr compiles. :class:`FusedAdamW` is
``torch.optim.AdamW(fused=True)`` for what the trainer uses (float ``lr`` and ``betas``, no
AMSGrad, no ``maximize``, no ``capturable``, no ``differentiable``) with those methods
written without the wrappers. Its step is the call of torch 2.14's
``torch.optim.adam._fused_adam``: ``step += 1`` on each parameter's float32 step tensor, then
``torch._fused_adamw_`` with the same arguments, then ``step -= found_inf``; so it updates
the parameters, moments and steps bitwise as torch's fused AdamW does.

Compatibility with torch, relied on by the trainer: it is a ``torch.optim.Optimizer`` (for
``torch.optim.lr_scheduler.LambdaLR``, which also imports no ``torch._dynamo``); its
parameter groups carry the keys of ``torch.optim.AdamW``'s; ``state_dict()`` and
``load_state_dict()`` use torch's format (``{"state": {index: {"step", "exp_avg",
"exp_avg_sq"}}, "param_groups": [... "params": [index, ...]]}``), so a checkpoint written by
either optimizer loads in the other; ``torch.amp.GradScaler`` drives it as torch's fused
AdamW (``_step_supports_amp_scaling``: the scaler sets ``grad_scale`` and ``found_inf`` on the
optimizer, the kernel unscales and skips a step with an inf or NaN gradient). Step hooks and
the profiler's ``Optimizer.step#`` record work as for any ``torch.optim.Optimizer``.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Iterable
from copy import deepcopy
from typing import Any

import torch

#: ``torch.optim.AdamW``'s options that :class:`FusedAdamW` does not implement, with the
#: only value it accepts; a group (given or loaded) with another value is refused.
FIXED_OPTIONS: dict[str, Any] = {
    "amsgrad": False,
    "maximize": False,
    "capturable": False,
    "differentiable": False,
}


class FusedAdamW(torch.optim.Optimizer):
    """``torch.optim.AdamW(params, lr, betas, eps, weight_decay, fused=True)`` without
    ``torch._dynamo`` (module docstring).

    Args:
        params: tensors, or parameter groups (dicts with ``"params"`` and per-group options
            such as ``"lr"`` and ``"weight_decay"``), of float tensors on the CPU or CUDA.
        lr, betas, eps, weight_decay: AdamW's options (floats), torch's defaults.

    Raises:
        ValueError: an option out of range (as torch's AdamW), or a group that sets an
            option of :data:`FIXED_OPTIONS` to another value.
    """

    def __init__(
        self,
        params: Iterable[torch.Tensor] | Iterable[dict[str, Any]],
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        weight_decay: float = 1e-2,
    ) -> None:
        for name, value in (("lr", lr), ("eps", eps), ("weight_decay", weight_decay)):
            if isinstance(value, torch.Tensor) or not value >= 0.0:
                raise ValueError(f"FusedAdamW: {name} must be a float >= 0, got {value!r}")
        if not all(isinstance(b, float) and 0.0 <= b < 1.0 for b in betas) or len(betas) != 2:
            raise ValueError(f"FusedAdamW: betas must be two floats in [0, 1), got {betas!r}")
        # the keys and order of torch.optim.AdamW(fused=True)'s defaults, so that the groups
        # and state dicts match torch's
        defaults = {
            "lr": lr, "betas": tuple(betas), "eps": eps, "weight_decay": weight_decay,
            "amsgrad": False, "maximize": False, "foreach": None, "capturable": False,
            "differentiable": False, "fused": True, "decoupled_weight_decay": True,
        }
        super().__init__(params, defaults)  # calls add_param_group below
        self._step_supports_amp_scaling = True

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a group: its ``"params"`` (a tensor or an ordered collection of leaf tensors,
        none of them in another group) and its options, the defaults filling the rest."""
        if not isinstance(param_group, dict):
            raise TypeError(f"param_group must be a dict, but got {type(param_group).__name__}")
        params = param_group["params"]
        if isinstance(params, set):
            raise TypeError("optimizer parameters need to be an ordered collection, not a set")
        param_group["params"] = [params] if isinstance(params, torch.Tensor) else list(params)
        for p in param_group["params"]:
            if not isinstance(p, torch.Tensor):
                raise TypeError(f"optimizer can only optimize Tensors, but one of the params is {torch.typename(p)}")
            if not (p.is_leaf or p.retains_grad):
                raise ValueError("can't optimize a non-leaf Tensor")
        for name, default in self.defaults.items():
            param_group.setdefault(name, default)
        _check_group(param_group)
        ids = [id(p) for group in (*self.param_groups, param_group) for p in group["params"]]
        if len(set(ids)) != len(ids):
            raise ValueError("some parameters appear more than once in the parameter groups")
        self.param_groups.append(param_group)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Drop the gradients (``set_to_none``) or set them to zero."""
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    if p.grad.grad_fn is not None:
                        p.grad.detach_()
                    else:
                        p.grad.requires_grad_(False)
                    p.grad.zero_()

    def state_dict(self) -> dict[str, Any]:
        """torch's format: parameters as their index over the groups in order; the state's
        tensors are the optimizer's own (not copies), as with ``torch.optim``."""
        for hook in self._optimizer_state_dict_pre_hooks.values():
            hook(self)
        index = {id(p): i for i, p in enumerate(p for group in self.param_groups for p in group["params"])}
        groups = [{**{k: v for k, v in g.items() if k != "params"}, "params": [index[id(p)] for p in g["params"]]}
                  for g in self.param_groups]
        state_dict = {"state": {index[id(p)]: s for p, s in self.state.items()}, "param_groups": groups}
        for hook in self._optimizer_state_dict_post_hooks.values():
            result = hook(self, state_dict)
            if result is not None:
                state_dict = result
        return state_dict

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Load a state of :meth:`state_dict`'s (or ``torch.optim.AdamW``'s) format: the saved
        groups' options replace the current ones; the moments are copied to each parameter's
        device and dtype, the step to a float32 tensor on its device (the fused kernel's).

        Raises:
            ValueError: another number of groups or of parameters in a group, or a saved
                group with an option this optimizer does not implement (:data:`FIXED_OPTIONS`).
        """
        state_dict = dict(state_dict)
        for hook in self._optimizer_load_state_dict_pre_hooks.values():
            result = hook(self, state_dict)
            if result is not None:
                state_dict = result
        saved_groups = deepcopy(state_dict["param_groups"])
        if len(saved_groups) != len(self.param_groups):
            raise ValueError("loaded state dict has a different number of parameter groups")
        if any(len(s["params"]) != len(g["params"]) for s, g in zip(saved_groups, self.param_groups)):
            raise ValueError("loaded state dict contains a parameter group that doesn't match the size of optimizer's group")
        for saved in saved_groups:
            _check_group(saved)
        param_of = {i: p for s, g in zip(saved_groups, self.param_groups) for i, p in zip(s["params"], g["params"])}
        state: defaultdict[torch.Tensor, dict[str, Any]] = defaultdict(dict)
        for i, values in state_dict["state"].items():
            if i in param_of:
                state[param_of[i]] = {k: _to_state(param_of[i], k, v) for k, v in values.items()}
            else:  # state of no parameter is kept as it is, as torch.optim does
                state[i] = values
        groups = []
        for saved, group in zip(saved_groups, self.param_groups):
            # this optimizer is fused and decoupled whatever wrote the state
            groups.append({**saved, "params": group["params"], "fused": True, "decoupled_weight_decay": True})
        self.state, self.param_groups = state, groups
        for hook in self._optimizer_load_state_dict_post_hooks.values():
            hook(self)

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        """One AdamW step over the parameters that have a gradient (``closure`` re-evaluates
        the loss first, with gradients enabled). With a ``torch.amp.GradScaler`` the scaler's
        ``grad_scale`` and ``found_inf`` reach the kernel."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        grad_scale: torch.Tensor | None = getattr(self, "grad_scale", None)
        found_inf: torch.Tensor | None = getattr(self, "found_inf", None)
        scale_on = {grad_scale.device: grad_scale} if grad_scale is not None else {}
        inf_on = {found_inf.device: found_inf} if found_inf is not None else {}
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            by_kind: dict[tuple[torch.device, torch.dtype], list[list[torch.Tensor]]] = {}
            for p in group["params"]:
                if p.grad is None:
                    continue
                if p.grad.is_sparse:
                    raise RuntimeError("FusedAdamW does not support sparse gradients")
                state = self.state[p]
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                lists = by_kind.setdefault((p.device, p.dtype), [[], [], [], [], []])
                for tensors, t in zip(lists, (p, p.grad, state["exp_avg"], state["exp_avg_sq"], state["step"])):
                    tensors.append(t)
            for (device, _), (params, grads, exp_avgs, exp_avg_sqs, steps) in by_kind.items():
                device_scale = scale_on.setdefault(device, grad_scale.to(device, non_blocking=True)) \
                    if grad_scale is not None else None
                device_inf = inf_on.setdefault(device, found_inf.to(device, non_blocking=True)) \
                    if found_inf is not None else None
                torch._foreach_add_(steps, 1)
                torch._fused_adamw_(
                    params, grads, exp_avgs, exp_avg_sqs, [], steps,
                    amsgrad=False, lr=group["lr"], beta1=beta1, beta2=beta2,
                    weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
                    grad_scale=device_scale, found_inf=device_inf,
                )
                if device_inf is not None:
                    torch._foreach_sub_(steps, [device_inf] * len(steps))
        return loss


def _check_group(group: dict[str, Any]) -> None:
    for name, only in FIXED_OPTIONS.items():
        if group.get(name, only) != only:
            raise ValueError(f"FusedAdamW: parameter group option {name}={group[name]!r} is not supported "
                             f"(only {only!r}); use torch.optim.AdamW")
    if isinstance(group["lr"], torch.Tensor):
        raise ValueError("FusedAdamW: parameter group lr must be a float, not a tensor")


def _to_state(p: torch.Tensor, key: str, value: Any) -> Any:
    if not isinstance(value, torch.Tensor):
        return value
    if key == "step":
        return value.to(dtype=torch.float32, device=p.device, copy=True)
    dtype = p.dtype if p.is_floating_point() else value.dtype
    return value.to(dtype=dtype, device=p.device, copy=True)
