"""Latency, parameter counts and peak memory of every VLA agent at smoke, cpu and paper scale.

``cpu`` is the agent as the training preset "cpu" builds it (its image size, chunk length,
replanning and the pi0 family's "cpu" size).

Random weights (no download). Each (agent, scale) runs in its own subprocess so that peak memory
(ru_maxrss on CPU, ``torch.cuda.max_memory_allocated`` on GPU) is per agent. Measured:

- ``act_chunk_ms``: an ``act`` call that plans a new chunk (percept pass + control pass + 10 Euler
  steps), median of ``--repeats``;
- ``act_step_ms``: mean ``act`` time per step over one chunk of ``n_action_steps`` (replanning
  amortised), median over repeats;
- ``prefix_ms`` / ``flow_ms``: the prefix (computed once per chunk) and the 10 expert steps;
- ``act_chunk_no_cache_ms`` (``--compare-cache``): the same chunk recomputing the prefix in every
  flow step, i.e. what the percept K/V cache saves;
- parameter counts (total / trainable / FDM / FDM at inference) and ``peak_mem_mb``;
  ``parameter_count``: :func:`fdvla_gym.agents.base.parameter_count`, what the benchmark tables show.

Writes ``outputs/benchmarks/policy_latency.json`` and prints a table, plus the FD-VLA / SmolVLA
act ratio, the FDM parameter overhead and the pi0 / SmolVLA size ratio at each scale.

    python benchmarks/policy_latency.py                      # smoke + cpu + paper (pi0 paper skipped on CPU)
    python benchmarks/policy_latency.py --scales smoke --repeats 20
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from fdvla_gym.agents.config import PRESET_NAMES

AGENTS = ["smolvla", "smolvla_force", "fdvla", "fdvla_force_token", "pi0", "pi0_force"]


def _prefix(core, inp: dict) -> dict:
    """Percept pass + control pass: the prefix K/V computed once per chunk."""
    import torch

    with torch.no_grad():
        cache = core.percept(inp["images"], inp["lang_ids"], inp["lang_mask"])
        control, _ = core.control_tokens(cache["f_v"], inp["state"], inp.get("force"))
        kv, valid = core.prefix(cache, control)
    return {"kv": kv, "valid": valid}


def _flow(core, inp: dict, box: dict, noise, num_steps: int):
    """The Euler steps of the expert over a cached prefix."""
    import torch

    from fdvla_gym.agents.vla.flow import euler_sample

    with torch.no_grad():
        return euler_sample(
            lambda x, t: core.velocity(box["kv"], box["valid"], inp["state"], x, t),
            noise,
            num_steps,
        )


def agent_kwargs(agent_name: str, scale: str) -> dict:
    """Config overrides of ``agent_name`` at ``scale``: an agent preset, or "cpu" (training preset)."""
    if scale != "cpu":
        return {"preset": scale}
    from fdvla_gym.train import PRESETS, agent_kwargs

    return agent_kwargs(agent_name, PRESETS["cpu"])


def worker(
    agent_name: str,
    scale: str,
    repeats: int,
    obs_size: int,
    device: str,
    compare_cache: bool,
    threads: int = 0,
) -> dict:
    import resource

    import torch

    from fdvla_gym import agents, spec
    from fdvla_gym.agents.base import parameter_count

    if threads:
        torch.set_num_threads(threads)
    dev = device if device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(0)
    t0 = time.perf_counter()
    agent = agents.make(agent_name, device=dev, **agent_kwargs(agent_name, scale))
    build_s = time.perf_counter() - t0
    agent.core.eval()
    obs = spec.example_observation(obs_size, instruction="insert the plug into the socket")
    sync = torch.cuda.synchronize if dev.startswith("cuda") else (lambda: None)

    def timed(fn) -> float:
        sync()
        t = time.perf_counter()
        fn()
        sync()
        return (time.perf_counter() - t) * 1e3

    agent.reset(seed=0)
    agent.act(obs)  # warm-up
    chunk_ms, step_ms, prefix_ms, flow_ms = [], [], [], []
    n_steps = agent.config.n_action_steps
    inp = agent.obs_inputs(obs)
    core = agent.core
    box: dict = {}
    for r in range(repeats):
        agent.reset(seed=r)
        chunk_ms.append(timed(lambda: agent.act(obs)))
        agent.reset(seed=r)
        step_ms.append(timed(lambda: [agent.act(obs) for _ in range(n_steps)]) / n_steps)
        prefix_ms.append(timed(lambda: box.update(_prefix(core, inp))))
        noise = torch.randn(1, agent.config.chunk_size, 7, device=dev)
        flow_ms.append(timed(lambda n=noise: _flow(core, inp, box, n, agent.config.num_steps)))
    result = {
        "agent": agent_name,
        "scale": scale,
        "device": dev,
        "repeats": repeats,
        "threads": torch.get_num_threads(),
        "build_s": build_s,
        "chunk_size": agent.config.chunk_size,
        "n_action_steps": n_steps,
        "image_size": agent.config.image_size,
        "prefix_tokens": int(box["valid"].shape[1]),
        "act_chunk_ms": statistics.median(chunk_ms),
        "act_step_ms": statistics.median(step_ms),
        "prefix_ms": statistics.median(prefix_ms),
        "flow_ms": statistics.median(flow_ms),
        "params": agent.parameter_counts(),
        "parameter_count": parameter_count(agent),
    }
    if compare_cache:
        from fdvla_gym.agents.vla.flow import euler_sample

        def no_cache():
            with torch.no_grad():

                def vel(x, t):
                    cache = core.percept(inp["images"], inp["lang_ids"], inp["lang_mask"])
                    control, _ = core.control_tokens(cache["f_v"], inp["state"], inp.get("force"))
                    kv, valid = core.prefix(cache, control)
                    return core.velocity(kv, valid, inp["state"], x, t)

                euler_sample(
                    vel,
                    torch.randn(1, agent.config.chunk_size, 7, device=dev),
                    agent.config.num_steps,
                )

        reps = max(1, min(repeats, 3 if scale == "paper" else repeats))
        result["act_chunk_no_cache_ms"] = statistics.median(timed(no_cache) for _ in range(reps))
    if dev.startswith("cuda"):
        result["peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
    else:
        result["peak_mem_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scales", nargs="+", default=list(PRESET_NAMES), choices=PRESET_NAMES)
    ap.add_argument("--agents", nargs="+", default=AGENTS, choices=AGENTS)
    ap.add_argument("--repeats", type=int, default=None, help="default: 20 (smoke, cpu), 3 (paper)")
    ap.add_argument("--obs-size", type=int, default=128, help="env image size fed to act")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    ap.add_argument("--include-pi0-paper", action="store_true",
                    help="also run pi0 at paper scale on CPU (~3.2B params, ~13 GB fp32)")  # fmt: skip
    ap.add_argument("--compare-cache", action="store_true", default=True)
    ap.add_argument("--no-compare-cache", dest="compare_cache", action="store_false")
    ap.add_argument("--out", default="outputs/benchmarks/policy_latency.json")
    ap.add_argument("--worker", nargs=2, metavar=("AGENT", "SCALE"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        name, scale = args.worker
        reps = args.repeats or (3 if scale == "paper" else 20)
        compare = args.compare_cache and name in ("smolvla", "fdvla")
        print(
            "RESULT "
            + json.dumps(
                worker(name, scale, reps, args.obs_size, args.device, compare, args.threads)
            )
        )
        return 0

    import torch

    on_gpu = args.device.startswith("cuda") or (args.device == "auto" and torch.cuda.is_available())
    results, skipped = [], []
    for scale in args.scales:
        for name in args.agents:
            if (
                scale == "paper"
                and name.startswith("pi0")
                and not (on_gpu or args.include_pi0_paper)
            ):
                skipped.append(
                    {
                        "agent": name,
                        "scale": scale,
                        "reason": "pi0 paper scale on CPU needs --include-pi0-paper",
                    }
                )
                continue
            cmd = [sys.executable, __file__, "--worker", name, scale, "--obs-size", str(args.obs_size),
                   "--device", args.device, "--threads", str(args.threads)] + (["--repeats", str(args.repeats)] if args.repeats else [])  # fmt: skip
            if not args.compare_cache:
                cmd.append("--no-compare-cache")
            print(f"[{scale}] {name} ...", flush=True)
            proc = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
            line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if proc.returncode != 0 or not line:
                skipped.append(
                    {"agent": name, "scale": scale, "reason": proc.stderr.strip().splitlines()[-1:]}
                )
                print(proc.stderr[-2000:], file=sys.stderr)
                continue
            results.append(json.loads(line[0][7:]))

    summary = {}
    for scale in args.scales:
        by = {r["agent"]: r for r in results if r["scale"] == scale}
        if "smolvla" in by and "fdvla" in by:
            s, f = by["smolvla"], by["fdvla"]
            summary[scale] = {
                "fdvla_over_smolvla_act_chunk": f["act_chunk_ms"] / s["act_chunk_ms"],
                "fdvla_over_smolvla_act_step": f["act_step_ms"] / s["act_step_ms"],
                "fdm_params": f["params"]["fdm"],
                "fdm_overhead_pct": 100 * f["params"]["fdm"] / s["params"]["total"],
                "fdm_inference_overhead_pct": 100
                * f["params"]["fdm_inference"]
                / s["params"]["total"],
            }
            if "pi0" in by:
                summary[scale]["pi0_over_smolvla_params"] = (
                    by["pi0"]["params"]["total"] / s["params"]["total"]
                )
            if "act_chunk_no_cache_ms" in f:
                summary[scale]["fdvla_percept_cache_speedup"] = (
                    f["act_chunk_no_cache_ms"] / f["act_chunk_ms"]
                )
    payload = {
        "benchmark": "policy_latency",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "results": results,
        "skipped": skipped,
        "summary": summary,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(payload, indent=2))

    hdr = f"{'scale':6} {'agent':18} {'chunk ms':>10} {'step ms':>9} {'prefix ms':>10} {'flow ms':>9} " \
          f"{'no-cache ms':>11} {'total M':>9} {'train M':>8} {'FDM M':>7} {'peak MB':>8}"  # fmt: skip
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        p = r["params"]
        nc = r.get("act_chunk_no_cache_ms")
        print(f"{r['scale']:6} {r['agent']:18} {r['act_chunk_ms']:10.1f} {r['act_step_ms']:9.2f} "
              f"{r['prefix_ms']:10.1f} {r['flow_ms']:9.1f} {f'{nc:.1f}' if nc else '-':>11} "
              f"{p['total'] / 1e6:9.2f} {p['trainable'] / 1e6:8.2f} {p['fdm'] / 1e6:7.4f} {r['peak_mem_mb']:8.0f}")  # fmt: skip
    for s in skipped:
        print(f"skipped {s['scale']} {s['agent']}: {s['reason']}")
    for scale, s in summary.items():
        print(f"[{scale}] FD-VLA / SmolVLA act (chunk) = {s['fdvla_over_smolvla_act_chunk']:.3f}, "
              f"FDM params = {s['fdm_params'] / 1e6:.2f}M = {s['fdm_overhead_pct']:.2f}% of SmolVLA "
              f"({s['fdm_inference_overhead_pct']:.2f}% used at inference)"
              + (f", percept-KV cache speed-up {s['fdvla_percept_cache_speedup']:.2f}x"
                 if "fdvla_percept_cache_speedup" in s else "")
              + (f", pi0 / SmolVLA params {s['pi0_over_smolvla_params']:.2f}x"
                 if "pi0_over_smolvla_params" in s else ""))  # fmt: skip
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
