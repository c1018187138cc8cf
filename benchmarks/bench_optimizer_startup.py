"""Start-up and step time of the trainer's optimizer against ``torch.optim.AdamW(fused=True)``.

``torch.optim``'s AdamW imports ``torch._dynamo`` on its first call; the trainer's
:class:`~m3tr.training.optim.FusedAdamW` calls the same fused kernel without it. Each run is
a fresh interpreter (``--rounds`` of each kind, alternating, so that the machine's load hits
both alike) that imports torch and the trainer, builds the study's model (``params.yaml``'s
``model:`` section with a profile's model overrides), its optimizer
(``build_optimizer(..., torch_optim=...)``), the trainer's ``LambdaLR`` and ``GradScaler``,
and takes a first step, then ``--steps`` more. The gradients are made from a seeded
generator, the same in every run, so both kinds take the same steps from the same weights.

Printed per kind: the CPU seconds (user + system, ``resource.getrusage``) from the
interpreter's start to the end of the imports, of building the model, of building the
optimizer and taking its first step, and in all; whether ``torch._dynamo`` was imported;
the median wall time of a later step (step + ``zero_grad`` + scheduler); a digest of the
final parameters and optimizer state (equal digests: the same numbers bitwise). Then the
ratios. It asserts nothing.

Usage: ``python benchmarks/bench_optimizer_startup.py [--rounds 5] [--steps 50] [--profile tiny]
[--threads 1]``
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
KINDS = ("torch", "m3tr")


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def child(kind: str, steps: int, profile: str, threads: int) -> dict:
    """One fresh process: the CPU of each start-up phase, the step times and the digest."""
    t_start = _cpu_s()
    import torch

    from m3tr.config import from_dict, load_yaml, merge_overrides
    from m3tr.model import build_model
    from m3tr.model.config import ModelConfig
    from m3tr.training.config import TrainConfig
    from m3tr.training.trainer import build_optimizer, lr_factor

    t_import = _cpu_s()
    torch.set_num_threads(threads)
    raw = load_yaml(REPO / "params.yaml")["model"]
    if profile != "none":
        raw = merge_overrides(raw, load_yaml(REPO / "profiles" / f"{profile}.yaml").get("model", {}),
                              f"profiles/{profile}.yaml:model", ModelConfig)
    torch.manual_seed(0)
    model, _ = build_model(from_dict(ModelConfig, raw, "params.yaml:model"))
    params = [p for p in model.parameters() if p.requires_grad]
    generator = torch.Generator().manual_seed(1)
    grads = [[torch.randn(p.shape, generator=generator) * 1e-2 for p in params] for _ in range(4)]
    t_model = _cpu_s()

    cfg = TrainConfig()
    total_steps = steps + 1
    optimizer = build_optimizer(model, cfg, torch.device("cpu"), torch_optim=kind == "torch")
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, total_steps, cfg))
    scaler = torch.amp.GradScaler("cuda", enabled=False)

    def one_step(i: int) -> None:
        for p, g in zip(params, grads[i % len(grads)]):
            p.grad = g.clone()
        scaler.unscale_(optimizer)
        scaler.step(optimizer)
        scaler.update()
        optimizer.zero_grad(set_to_none=True)
        scheduler.step()

    one_step(0)
    t_first = _cpu_s()
    dynamo = "torch._dynamo" in sys.modules
    times = []
    for i in range(1, steps + 1):
        w0 = time.perf_counter()
        one_step(i)
        times.append(time.perf_counter() - w0)
    digest = hashlib.sha256()
    for p in params:
        digest.update(p.detach().numpy().tobytes())
    for s in optimizer.state_dict()["state"].values():
        for k in ("step", "exp_avg", "exp_avg_sq"):
            digest.update(s[k].numpy().tobytes())
    return {
        "kind": kind, "import_s": t_import - t_start, "model_s": t_model - t_import,
        "optimizer_s": t_first - t_model, "total_s": t_first - t_start, "dynamo": dynamo,
        "step_ms": 1e3 * statistics.median(times), "digest": digest.hexdigest()[:16],
        "parameters": sum(p.numel() for p in params),
    }


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.1f} (1 min), {five:.1f} (5 min) on {os.cpu_count()} CPUs"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="fresh processes of each kind")
    parser.add_argument("--steps", type=int, default=50, help="steps timed after the first")
    parser.add_argument("--profile", default="tiny", help="profiles/NAME.yaml's model overrides ('none': params.yaml's)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--child", choices=KINDS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.steps, args.profile, args.threads)))
        return 0

    print(f"start: {_load()}")
    runs: dict[str, list[dict]] = {k: [] for k in KINDS}
    for r in range(args.rounds):
        for kind in KINDS if r % 2 == 0 else KINDS[::-1]:
            out = subprocess.run([sys.executable, __file__, "--child", kind, "--steps", str(args.steps),
                                  "--profile", args.profile, "--threads", str(args.threads)],
                                 capture_output=True, text=True, check=True, cwd=REPO)
            runs[kind].append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"model: params.yaml with profile {args.profile!r}, {runs['m3tr'][0]['parameters']:,} parameters; "
          f"{args.rounds} fresh processes of each kind, alternating; {args.threads} thread(s)")
    med = {k: {key: statistics.median(r[key] for r in v) for key in ("import_s", "model_s", "optimizer_s",
                                                                     "total_s", "step_ms")} for k, v in runs.items()}
    names = {"torch": "torch.optim.AdamW(fused=True)", "m3tr": "m3tr FusedAdamW"}
    print("CPU seconds (median): import | model | optimizer + first step | in all; torch._dynamo imported; step (wall)")
    for kind in KINDS:
        m = med[kind]
        dynamo = sorted({r["dynamo"] for r in runs[kind]})
        print(f"  {names[kind]:30s} {m['import_s']:5.2f} | {m['model_s']:5.2f} | {m['optimizer_s']:5.2f} | "
              f"{m['total_s']:5.2f} s; {dynamo}; {m['step_ms']:.2f} ms")
    print(f"  in all: m3tr / torch = {med['m3tr']['total_s'] / med['torch']['total_s']:.2f} "
          f"({med['torch']['total_s'] - med['m3tr']['total_s']:.2f} s less); optimizer + first step "
          f"{med['torch']['optimizer_s']:.2f} s -> {med['m3tr']['optimizer_s']:.2f} s; "
          f"step m3tr / torch = {med['m3tr']['step_ms'] / med['torch']['step_ms']:.2f}")
    digests = {r["digest"] for v in runs.values() for r in v}
    print(f"  final parameters and optimizer states: {'identical' if len(digests) == 1 else 'DIFFERENT'} "
          f"in all runs ({', '.join(sorted(digests))})")
    print(f"done: {_load()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
