"""The demo's training step on the CPU, this tree against a reference commit, side by side.

Each tree's step (its ``configs/demo.yaml`` model, loss and optimizer, ``trainer.batch_size``
crops) runs in its own subprocess: the current tree from this checkout's ``src``, the
reference (default ``26ba9f8``) from ``git archive REF | tar -x`` into a temporary folder, run
with ``PYTHONPATH=TMP/src`` (the same worker code below, which uses only API both trees have).
A third worker runs this tree with the CPU step's switches off (``optim.fused=false
trainer.channels_last=false``: the slow twins of docs/training.md, "CPU step profile"), so the
gain of the switches is separated from the model changes since the reference. After a warm-up
the workers take turns, ``--rounds`` rounds of ``--steps`` steps each, so a change of the
machine's load hits every column alike.

One step is the Lightning step's work without Lightning's loop: ``forward`` (the module's
training forward, the image layout switch included), ``loss`` (``glissando_loss``),
``backward`` and ``optimizer`` (the logged gradient norm of ``on_before_optimizer_step``,
``optimizer.step()``, ``zero_grad``); with ``--data ROOT`` also ``data`` (the next batch from
the demo's DataLoader, ``data.num_workers`` workers, over the NOCS-format set at ROOT); without
it, batches are synthetic random tensors of the demo's shapes (64x64 crops, 512 points). Phase
times are medians (ms) over all timed steps; steps/s is the total timed steps over the summed
step time. The header gives the CPU (`glissando.devices.cpu_line`), the 2048^2 float32 matmul
rate measured in the same run, torch's threads, the load average, the date and the commits.

``--profile``: torch.profiler over ``--profile-steps`` steps of this tree (after a warm-up), the
ops with the most self CPU time per phase.

Usage (about 3 minutes on a 2-core CPU)::

    PYTHONPATH=src .venv/bin/python benchmarks/bench_train_step.py [--ref 26ba9f8]
        [--rounds 5] [--steps 20] [--data runs/demo/data] [--set key=value ...]
    PYTHONPATH=src .venv/bin/python benchmarks/bench_train_step.py --profile
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PHASES = ("data", "forward", "loss", "backward", "optimizer")
NOCS_CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
#: The CPU step's switches off: this tree's slow twins.
SLOW_SWITCHES = ["optim.fused=false", "trainer.channels_last=false"]


# -- the worker: one tree's step (runs with that tree's glissando on the path) ----------------
def synthetic_batch(model_config, b: int, seed: int) -> dict:
    import torch

    g = torch.Generator().manual_seed(seed)
    h, w = model_config.image_size
    K = torch.tensor([[1.2 * w, 0.0, (w - 1) / 2], [0.0, 1.2 * w, (h - 1) / 2], [0.0, 0.0, 1.0]])
    q = torch.nn.functional.normalize(torch.randn(b, 4, generator=g), dim=1)
    x, y, z, r = q.unbind(1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * r), 2 * (x * z + y * r),
            2 * (x * y + z * r), 1 - 2 * (x * x + z * z), 2 * (y * z - x * r),
            2 * (x * z - y * r), 2 * (y * z + x * r), 1 - 2 * (x * x + y * y),
        ],
        dim=1,
    ).reshape(b, 3, 3)  # fmt: skip
    image = torch.rand(b, 3, h, w, generator=g)
    image[:, :, : h // 8] = 0.0  # masked background rows, as input_masked crops have
    category_id = torch.randint(1, 7, (b,), generator=g)
    mask = torch.ones(b, h, w)
    mask[:, : h // 8] = 0.0
    extra = {}
    if getattr(model_config, "nocs_head", False):  # trees before the dense head have none
        extra = {"nocs": (torch.rand(b, 3, h, w, generator=g) - 0.5) * mask[:, None]}
    return {
        **extra,
        "mask": mask,
        "image": image,
        "K_crop": K.expand(b, 3, 3).contiguous(),
        "points": torch.rand(b, model_config.num_points, 3, generator=g) - 0.5,
        "R": R,
        "t": torch.stack(
            [0.1 * torch.randn(b, generator=g), torch.zeros(b), 0.6 + torch.rand(b)], 1
        ),
        "s": 0.15 + 0.2 * torch.rand(b, generator=g),
        "symmetric": torch.isin(category_id, torch.tensor([1, 2, 4])),
        "category_id": category_id,
        "category": [NOCS_CATEGORIES[int(k) - 1] for k in category_id],
        "handle_visible": torch.rand(b, generator=g) < 0.7,
    }


class Step:
    """One tree's demo training step, phase by phase."""

    def __init__(self, tree: Path, overrides: list[str], data_root: str | None, seed: int = 0):
        import torch

        from glissando import losses
        from glissando.train import module as module_lib
        from glissando.train.config import load_config, model_config_from

        self.torch, self.losses = torch, losses
        config = load_config(tree / "configs" / "demo.yaml", overrides)
        self.config = config
        model_config = model_config_from(config["model"])
        torch.manual_seed(seed)
        self.module = module_lib.GlissandoLightningModule(
            model=model_config.to_dict(), categories=list(NOCS_CATEGORIES), train=config
        ).train()
        self.module.log = lambda *args, **kwargs: None  # no trainer: the logged value is computed
        params = list(self.module.parameters())
        optim = config["optim"]
        if hasattr(module_lib, "make_optimizer"):
            self.optimizer = module_lib.make_optimizer(params, optim)
        else:  # the reference's configure_optimizers, without the lr schedule
            kind = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW}[optim["optimizer"]]
            self.optimizer = kind(
                params, lr=float(optim["lr"]), weight_decay=float(optim["weight_decay"])
            )
        b = int(config["trainer"]["batch_size"])
        self.loader = None
        if data_root:
            from glissando.train.data import GlissandoDataModule

            config["data"]["root"] = data_root
            datamodule = GlissandoDataModule(config, model_config)
            datamodule.setup("fit")
            self.loader = datamodule.train_dataloader()
            self.iterator = iter(self.loader)
        else:
            self.batches = [synthetic_batch(model_config, b, seed + k) for k in range(4)]
        self.count = 0
        self.fused = bool(self.optimizer.defaults.get("fused"))

    def next_batch(self):
        self.count += 1
        if self.loader is None:
            return self.batches[self.count % len(self.batches)]
        while True:
            try:
                batch = next(self.iterator)
            except StopIteration:
                self.iterator = iter(self.loader)
                continue
            if batch is not None:
                return batch

    def run(self, steps: int, label=None) -> dict[str, list[float]]:
        """``steps`` steps; per phase, each step's seconds. ``label(phase)``: a context
        manager around each phase (the profiler's ``record_function``)."""
        import contextlib

        label = label or (lambda _phase: contextlib.nullcontext())
        times = {phase: [] for phase in PHASES}
        clock = time.perf_counter
        module = self.module
        for _ in range(steps):
            t0 = clock()
            with label("data"):
                batch = self.next_batch()
            t1 = clock()
            with label("forward"):
                output = module(batch, training=True)
            t2 = clock()
            with label("loss"):
                loss = self.losses.glissando_loss(output, batch, module.loss_config)["loss"]
            t3 = clock()
            with label("backward"):
                loss.backward()
            t4 = clock()
            with label("optimizer"):
                module.on_before_optimizer_step(self.optimizer)
                self.optimizer.step()
                self.optimizer.zero_grad(set_to_none=True)
            t5 = clock()
            for phase, seconds in zip(PHASES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                times[phase].append(seconds)
        return times


def worker_main(args) -> None:
    import torch

    step = Step(Path(args.tree), args.set, args.data)
    step.run(args.warmup)
    info = {
        "ready": True,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "fused": step.fused,
        "channels_last": step.config["trainer"].get("channels_last", "(none)"),
        "num_workers": step.config["data"]["num_workers"] if args.data else None,
    }
    print(json.dumps(info), flush=True)
    for line in sys.stdin:
        command = line.split()
        if not command or command[0] == "quit":
            break
        print(json.dumps(step.run(int(command[1]))), flush=True)


# -- the parent ----------------------------------------------------------------------------
def git(*args: str) -> str:
    return subprocess.run(
        ["git", *args], cwd=ROOT, check=True, capture_output=True, text=True
    ).stdout.strip()


class Worker:
    def __init__(self, name: str, tree: Path, overrides: list[str], args):
        self.name, self.tree = name, tree
        env = {**os.environ, "PYTHONPATH": str(tree / "src")}
        command = [sys.executable, str(Path(__file__).resolve()), "--worker", "--tree", str(tree)]
        command += ["--warmup", str(args.warmup)]
        if args.data:
            command += ["--data", str(Path(args.data).resolve())]
        for item in overrides:
            command += ["--set", item]
        self.process = subprocess.Popen(
            command, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        self.times = {phase: [] for phase in PHASES}
        self.info = None

    def ready(self) -> dict:
        if self.info is None:
            line = self.process.stdout.readline()
            if not line:
                raise SystemExit(f"bench_train_step: the {self.name} worker failed (see above)")
            self.info = json.loads(line)
        return self.info

    def run(self, steps: int) -> None:
        self.process.stdin.write(f"run {steps}\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise SystemExit(f"bench_train_step: the {self.name} worker died (see above)")
        for phase, values in json.loads(line).items():
            self.times[phase].extend(values)

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.stdin.write("quit\n")
            self.process.stdin.flush()
            self.process.wait(timeout=60)


def header_lines(args, ref_commit: str) -> list[str]:
    import torch

    from bench_model import matmul_rate  # the machine's anchor, one definition for the benches
    from glissando.devices import cpu_line

    head = git("rev-parse", "--short", "HEAD")
    dirty = (
        " (+ uncommitted changes)" if git("status", "--porcelain", "--untracked-files=no") else ""
    )
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    return [
        f"date {datetime.date.today().isoformat()}, current {head}{dirty}, reference {ref_commit}",
        f"CPU: {cpu_line()}; {os.cpu_count()} logical CPUs",
        f"matmul 2048^2 float32: {matmul_rate(5) / 1e9:.1f} GFLOP/s; torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; load average at start {load}",
        "batches: "
        + (f"the demo DataLoader over {args.data}" if args.data else "synthetic (64x64, 512 pts)"),
    ]


def table(workers: list[Worker]) -> list[str]:
    measured = [p for p in PHASES if any(statistics.median(w.times[p]) > 5e-5 for w in workers)]
    names = [w.name for w in workers]
    rows = [["phase (median ms)", *names]]
    for phase in measured:
        rows.append([phase, *(f"{1e3 * statistics.median(w.times[phase]):.1f}" for w in workers)])
    totals = [sum(sum(w.times[p]) for p in PHASES) for w in workers]
    rates = [len(w.times["forward"]) / total for w, total in zip(workers, totals)]
    rows.append(["step (mean ms)", *(f"{1e3 / r:.1f}" for r in rates)])
    rows.append(["steps/s", *(f"{r:.2f}" for r in rates)])
    rows.append(["ratio to reference (steps/s)", *(f"{r / rates[-1]:.2f}x" for r in rates)])
    widths = [max(len(row[k]) for row in rows) for k in range(len(rows[0]))]
    lines = []
    for i, row in enumerate(rows):
        lines.append(
            "| "
            + " | ".join(
                c.ljust(widths[k]) if k == 0 else c.rjust(widths[k]) for k, c in enumerate(row)
            )
            + " |"
        )
        if i == 0:
            lines.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return lines


def compare(args) -> None:
    ref_commit = git("rev-parse", "--short", args.ref)
    temp = Path(tempfile.mkdtemp(prefix="bench_train_step_"))
    try:
        archive = subprocess.run(
            ["git", "archive", ref_commit], cwd=ROOT, check=True, capture_output=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(temp)], input=archive, check=True)
        for line in header_lines(args, ref_commit):
            print(line, flush=True)
        columns = [
            ("current", ROOT, args.set),
            ("current, switches off", ROOT, SLOW_SWITCHES + args.set),
            (f"reference {ref_commit}", temp, []),
        ]
        workers = []
        try:
            for name, tree, overrides in columns:  # one at a time: warm-ups do not overlap
                workers.append(Worker(name, tree, overrides, args))
                info = workers[-1].ready()
                print(f"{name}: {json.dumps(info)}", flush=True)
            for r in range(args.rounds):
                order = workers if r % 2 == 0 else workers[::-1]
                for w in order:
                    w.run(args.steps)
                print(f"round {r + 1}/{args.rounds} done", file=sys.stderr, flush=True)
        finally:
            for w in workers:
                w.close()
        print(
            f"{args.rounds} rounds x {args.steps} steps per column after {args.warmup} warm-up "
            f"steps, batch of the demo config; load average at end "
            + ", ".join(f"{v:.2f}" for v in os.getloadavg())
        )
        for line in table(workers):
            print(line)
    finally:
        shutil.rmtree(temp, ignore_errors=True)


def profile(args) -> None:
    import torch
    from torch.profiler import ProfilerActivity, record_function

    for line in header_lines(args, "(none: profile of the current tree)"):
        print(line)
    step = Step(ROOT, args.set, args.data)
    step.run(args.warmup)
    with torch.profiler.profile(activities=[ProfilerActivity.CPU]) as prof:
        times = step.run(args.profile_steps, label=record_function)
    print(
        f"{args.profile_steps} profiled steps, median ms per phase (with profiler overhead): "
        + ", ".join(f"{p} {1e3 * statistics.median(v):.1f}" for p, v in times.items())
    )
    # Each op's self time goes to the phase whose record_function range encloses it.
    totals: dict[str, dict[str, list[float]]] = {p: {} for p in PHASES}
    phase_of = {}
    for event in prof.events():
        parent, phase = event, None
        while parent is not None:
            if parent.name in PHASES:
                phase = parent.name
                break
            parent = parent.cpu_parent
        if phase is None or event.name in PHASES:
            continue
        entry = totals[phase].setdefault(event.name, [0.0, 0])
        entry[0] += event.self_cpu_time_total
        entry[1] += 1
        phase_of[event.name] = phase
    n = args.profile_steps
    for phase in PHASES:
        ops = sorted(totals[phase].items(), key=lambda kv: -kv[1][0])
        total = sum(v[0] for v in totals[phase].values())
        if not ops:
            continue
        print(
            f"\n{phase}: {total / 1e3 / n:.1f} ms self CPU per step, "
            f"{sum(v[1] for v in totals[phase].values()) / n:.0f} ops per step"
        )
        for name, (us, calls) in ops[: args.top]:
            print(
                f"  {us / 1e3 / n:8.2f} ms {100 * us / max(total, 1):5.1f}%  "
                f"{calls / n:6.1f} calls  {name}"
            )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ref", default="26ba9f8", help="reference commit (default 26ba9f8)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20, help="steps per column per round")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--data", help="NOCS-format root: batches from the demo's DataLoader")
    parser.add_argument("--set", action="append", default=[], help="config override (current)")
    parser.add_argument("--profile", action="store_true", help="profile the current tree")
    parser.add_argument("--profile-steps", type=int, default=10)
    parser.add_argument("--top", type=int, default=12, help="ops per phase in --profile")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--tree", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker_main(args)
    elif args.profile:
        profile(args)
    else:
        compare(args)


if __name__ == "__main__":
    main()
