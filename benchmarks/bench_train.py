"""Training and prediction throughput of the default profile on the CPU.

1. **Reference vs fast training step**, in one process: for every thread count and batch
   size asked for, the default model with its fast kernels (``pillar_max``, per-group
   self-attention, fused AdamW, no NaN fill of new tensors) and the same model with the
   reference kernels (``m3tr.model.set_reference_kernels``, plain AdamW, the NaN fill of
   deterministic mode: the code before the speed-up) run alternately on the same batches
   from the same weights, so that the machine's load hits both alike. Printed: samples/s
   of each (optimizer steps only: forward, losses, backward, clipping, AdamW) and their
   ratio, from the median wall time of a step and, as ``cpu``, from its median CPU time
   (what the step costs on an idle machine with one thread; with more threads it also
   counts their spinning), and where the fast step spends its time (forward / losses
   with matching / backward / clipping + optimizer).
2. **The training stage's loop** (``pipeline.train_model`` as ``stages/model.py`` runs it,
   validation off): samples/s of one process and of 2 DDP processes (gloo; the ratio is
   the DDP scaling on this machine) and prediction samples/s. ``--ab-only`` skips it.

Uses the tables under ``data/`` (the default study's ``av2`` dataset) when they exist,
else the hand-made test world of ``tests/training_world.py`` with the default model
configuration. It prints figures and asserts nothing; the load average is printed with
them (the ratio of part 1 is the figure to trust on a shared machine).

Usage: ``python benchmarks/bench_train.py [--model maptrv2] [--steps 12] [--threads 1]
[--ab-threads 1,2] [--ab-batches 2,8] [--ab-only] [--params P --data D]``
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def _params_and_data(model: str, steps: int, tmp: Path, params_path: Path, data_root: Path) -> tuple[dict, Path, str]:
    from m3tr.config import load_yaml

    params = load_yaml(params_path)
    if (data_root / "scenarios" / "av2" / "scenario_samples.parquet").is_file():
        source = f"{data_root} (av2 tables)"
    else:
        sys.path.insert(0, str(REPO / "tests"))
        from training_world import make_world

        world = make_world(tmp / "world", n_points=20000)
        params["datasets"] = world["datasets"]
        params["models"] = {k: {**v, "dataset": "tiny"} for k, v in params["models"].items()}
        data_root = tmp / "world" / "data"
        source = "tests/training_world.py (4 train samples, 20k LiDAR points each; one step per epoch)"
    params = copy.deepcopy(params)
    params["train"].update(epochs=1, max_steps_per_epoch=steps, val_every_epochs=0, device="cpu",
                           checkpoint_every_steps=0)
    if "tests" in source:  # too few samples for an epoch of `steps` steps (even per DDP rank)
        params["train"].update(epochs=steps, max_steps_per_epoch=1)
    return params, data_root, source


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.1f} (1 min), {five:.1f} (5 min) on {os.cpu_count()} CPUs"


# ------------------------------------------------------------------ reference vs fast step


class _Step:
    """One training step of a model (forward, losses, backward, clipping, AdamW), timed by phase."""

    PHASES = ("forward", "losses + matching", "backward", "clip + optimizer")

    def __init__(self, model_cfg, train_cfg, reference: bool) -> None:
        from m3tr.model import build_model, set_reference_kernels
        from m3tr.training.trainer import build_optimizer, param_groups

        torch.manual_seed(train_cfg.seed)
        self.model, self.criterion = build_model(model_cfg)
        self.model.train()
        self.reference = reference
        self.clip = train_cfg.grad_clip_norm
        if reference:
            set_reference_kernels(self.model)
            self.optimizer = torch.optim.AdamW(param_groups(self.model, train_cfg), lr=train_cfg.lr,
                                               weight_decay=train_cfg.weight_decay)
        else:
            self.optimizer = build_optimizer(self.model, train_cfg, torch.device("cpu"))
        self.times: list[list[float]] = []
        self.cpu_times: list[float] = []

    def __call__(self, batch: dict, record: bool) -> None:
        torch.utils.deterministic.fill_uninitialized_memory = self.reference
        c0 = time.process_time()
        t0 = time.perf_counter()
        outputs = self.model(batch)
        t1 = time.perf_counter()
        total = self.criterion.total(self.criterion(outputs, batch))
        t2 = time.perf_counter()
        total.backward()
        t3 = time.perf_counter()
        if self.clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.clip)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        t4 = time.perf_counter()
        if record:
            self.times.append([t1 - t0, t2 - t1, t3 - t2, t4 - t3])
            self.cpu_times.append(time.process_time() - c0)

    def rate(self, batch_size: int) -> float:
        return batch_size / statistics.median(sum(t) for t in self.times)

    def cpu_rate(self, batch_size: int) -> float:
        return batch_size / statistics.median(self.cpu_times)

    def phases_ms(self) -> list[float]:
        return [1e3 * statistics.median(t[i] for t in self.times) for i in range(len(self.PHASES))]


def reference_vs_fast(job, train_set, threads: list[int], batches: list[int], steps: int) -> None:
    """Print samples/s of the reference and the fast training step, alternating on the same batches."""
    from m3tr.training.data import collate

    torch.use_deterministic_algorithms(True, warn_only=True)  # the trainer's CPU default
    print("reference vs fast training step (same process, alternating steps; median step time):")
    for n_threads in threads:
        torch.set_num_threads(n_threads)
        for bs in batches:
            items = [train_set[i % len(train_set)] for i in range(4 * bs)]
            data = [collate(items[j * bs:(j + 1) * bs]) for j in range(4)]
            ref = _Step(job.model_config, job.train, reference=True)
            fast = _Step(job.model_config, job.train, reference=False)
            for i in range(steps + 2):  # the first two steps of each warm up
                for step in (ref, fast) if i % 2 == 0 else (fast, ref):
                    step(data[i % len(data)], record=i >= 2)
            r_ref, r_fast = ref.rate(bs), fast.rate(bs)
            c_ref, c_fast = ref.cpu_rate(bs), fast.cpu_rate(bs)
            phases = ", ".join(f"{name} {ms:.1f}" for name, ms in zip(_Step.PHASES, fast.phases_ms()))
            print(f"  {n_threads} thread(s), batch {bs}: reference {r_ref:6.2f} samples/s, fast {r_fast:6.2f} "
                  f"samples/s: {r_fast / r_ref:.2f}x | cpu: reference {c_ref:6.2f}, fast {c_fast:6.2f}: "
                  f"{c_fast / c_ref:.2f}x   (fast step, ms: {phases})")
    torch.use_deterministic_algorithms(False)


# ------------------------------------------------------------------ the stage's loop


class _Clock:
    """Times optimizer steps 2..N (the first step pays one-off allocation costs)."""

    def __init__(self) -> None:
        self.times: list[float] = []

    def __call__(self, step: int) -> None:
        self.times.append(time.perf_counter())

    def rate(self, samples_per_step: int) -> float:
        if len(self.times) < 2:
            return float("nan")
        return (len(self.times) - 1) * samples_per_step / (self.times[-1] - self.times[0])


def _ddp_worker(rank: int, world: int, params: dict, data_root: str, out: str, model: str, threads: int) -> None:
    import torch.distributed as dist

    from m3tr.config import Params
    from m3tr.training import pipeline

    torch.set_num_threads(threads)
    dist.init_process_group("gloo", init_method=f"file://{out}/pg", rank=rank, world_size=world)
    clock = _Clock()
    try:
        pipeline.train_model(model, Params(params), data_root, Path(out) / "models_ddp", track=False, on_step=clock)
    finally:
        dist.destroy_process_group()
    Path(out, f"rank{rank}.json").write_text(json.dumps(clock.times))


def stage_loop(args, params: dict, data_root: Path, tmp: Path) -> None:
    from m3tr.config import Params
    from m3tr.model.config import dataset_kwargs
    from m3tr.training import pipeline

    torch.set_num_threads(args.threads)
    bs = params["train"]["batch_size"] * params["train"]["grad_accum_steps"]
    print(f"the training stage's loop: batch {bs} per process; {args.threads} thread(s) per process")
    clock = _Clock()
    pipeline.train_model(args.model, Params(params), data_root, tmp / "models", track=False, on_step=clock)
    single = clock.rate(bs)
    print(f"  train, 1 process:        {single:8.2f} samples/s")

    torch.multiprocessing.spawn(_ddp_worker, args=(2, params, str(data_root), str(tmp), args.model, args.threads),
                                nprocs=2, join=True)
    times = json.loads((tmp / "rank0.json").read_text())
    ddp = (len(times) - 1) * bs * 2 / (times[-1] - times[0]) if len(times) > 1 else float("nan")
    print(f"  train, 2 DDP processes:  {ddp:8.2f} samples/s  ({ddp / single:.2f}x one process)")

    pred_params = copy.deepcopy(params)
    pred_params["predict"].update(device="cpu", checkpoint="last")
    job = pipeline.resolve_job(args.model, Params(pred_params), data_root)
    model, _ = pipeline.load_trained(tmp / "models" / args.model, "last")
    tables = pipeline.MapTables(job.paths, model.cfg.num_points, model.cfg.point_dims)
    idx = tables.split_samples(pred_params["evaluate"]["split"])
    kwargs = dataset_kwargs(model.cfg, cache_lidar=True)
    pipeline.predict(model, tables, idx[:2], ["no_prior"], job.spec.uses_prior, "cpu", 4, dataset_kwargs=kwargs,
                     progress=False)  # warm-up
    start = time.perf_counter()
    pipeline.predict(model, tables, idx, ["no_prior"], job.spec.uses_prior, "cpu",
                     pred_params["predict"]["batch_size"], dataset_kwargs=kwargs, progress=False)
    rate = len(idx) / (time.perf_counter() - start)
    print(f"  predict, 1 process:      {rate:8.2f} samples/s  ({len(idx)} val samples, batch "
          f"{pred_params['predict']['batch_size']})")


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="maptrv2", help="a key of the models: section")
    parser.add_argument("--steps", type=int, default=12, help="optimizer steps timed per run")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process of the stage's loop")
    parser.add_argument("--ab-threads", type=_ints, default=[1, 2], help="thread counts of the reference vs fast step")
    parser.add_argument("--ab-batches", type=_ints, default=[2, 8], help="batch sizes of the reference vs fast step")
    parser.add_argument("--ab-only", action="store_true", help="skip the stage's loop, DDP and prediction")
    parser.add_argument("--params", type=Path, default=REPO / "params.yaml")
    parser.add_argument("--data", type=Path, default=REPO / "data", help="root of labels/, split/, scenarios/")
    args = parser.parse_args()
    from m3tr.config import Params
    from m3tr.training import pipeline

    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        params, data_root, source = _params_and_data(args.model, args.steps, tmp, args.params, args.data)
        job = pipeline.resolve_job(args.model, Params(params), data_root)
        tables = pipeline.MapTables(job.paths, job.model_config.num_points, job.model_config.point_dims)
        train_set = pipeline.build_train_set(job, tables)
        print(f"data: {source}; model {args.model}; {_load()}")
        reference_vs_fast(job, train_set, args.ab_threads, args.ab_batches, args.steps)
        if not args.ab_only:
            stage_loop(args, params, data_root, tmp)
        print(f"done; {_load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
