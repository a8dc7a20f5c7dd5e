"""How much contact force each observation carries, and what force buys, per task (v1 envs).

(a) Held-out R² of the true contact force ``fz`` (mean of the last 50 ms) from: the UR5e F/T
    sensor, the state with ``ur5e`` joint torques, with ``ideal`` torques, without torques,
    without torques plus the controller's last commanded TCP target and its deflection
    (target - TCP), the one-feature impedance estimate ``K * (target_z - tcp_z)`` (``K`` the
    controller's translational stiffness), and the wrist image + state through a small probe
    CNN. Ridge regressions (standardised features) and the probe are fitted on the force
    expert's episodes of ``--train-episodes`` seeds and scored on ``--test-episodes`` others
    (all seeds >= 5000).
(b) Success of the force expert, the strongest force-blind expert, the task's simple blind
    strategies and random actions on ``--episodes`` seeds from 5000 (``--episodes 0``: none).

Writes ``outputs/benchmarks/force_information.json`` and prints both tables::

    python benchmarks/force_information.py [--episodes 100] [--tasks PressButton ...]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import fdvla_gym  # noqa: F401
from fdvla_gym.envs.registration import env_id_for
from fdvla_gym.envs.sensors import JointTorqueSensor
from fdvla_gym.spec import TASK_NAMES

SEED0 = 5000
TORQUE = slice(12, 18)  # the torque entries of the 26-d state
TCP_POS = slice(18, 21)  # the TCP position entries (forward kinematics of the joints)
NO_TORQUES = np.r_[0:12, 18:26]


def _step_record(env, obs, ur5e_torque: JointTorqueSensor) -> dict:
    inner = env.unwrapped
    robot = inner.robot
    q, qd = robot.joint_state()
    gravity = inner.sim.inverse_dynamics(robot.body, q, [0.0] * 6, [0.0] * 6)
    state_ideal = obs["state"].astype(np.float64)
    state_ur5e = state_ideal.copy()
    state_ur5e[TORQUE] = ur5e_torque.measure(q, qd, robot.last_torques, gravity)
    # the impedance law's position target after this step: the step's move has ended, so the
    # moving reference equals it (read only; the controller is not touched)
    target = np.array(robot.target_pos, dtype=np.float64)
    deflection = target - state_ideal[TCP_POS]
    stiffness = float(robot.gains.translational_stiffness)
    return {
        "fz": float(inner.sensor.true_window()[-12:, 2].mean()),
        "ft": float(obs["force"][-12:, 2].mean()),
        "state_ideal": state_ideal,
        "state_ur5e": state_ur5e,
        "state_target": np.concatenate([state_ideal[NO_TORQUES], target, deflection]),
        "k_dz": stiffness * deflection[2],
        "wrist": obs["images"]["wrist"],
    }


def collect(task: str, seeds, image_size: int) -> list[list[dict]]:
    """Force-expert episodes with the F/T sensor, ideal torques (ur5e recomputed alongside)."""
    env = gym.make(env_id_for(task), joint_torque="ideal", image_size=image_size)
    episodes = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        ur5e = JointTorqueSensor("ur5e")
        ur5e.reset(np.random.default_rng([seed, 7]), env.unwrapped.robot.joint_state()[0])
        expert = env.unwrapped.make_expert(seed=seed)
        rows = []
        while True:
            obs, _, terminated, truncated, _ = env.step(expert.act(obs))
            rows.append(_step_record(env, obs, ur5e))
            if terminated or truncated:
                break
        episodes.append(rows)
    env.close()
    return episodes


def ridge_r2(x_train, y_train, x_test, y_test, alpha: float = 1.0) -> float:
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-8
    a, b = (x_train - mu) / sd, (x_test - mu) / sd
    a1 = np.hstack([a, np.ones((len(a), 1))])
    w = np.linalg.solve(a1.T @ a1 + alpha * np.eye(a1.shape[1]), a1.T @ y_train)
    pred = np.hstack([b, np.ones((len(b), 1))]) @ w
    return float(1 - np.sum((y_test - pred) ** 2) / np.sum((y_test - y_test.mean()) ** 2))


def probe_r2(train, test, steps: int = 400, seed: int = 0) -> float:
    """Small CNN on the wrist image (3, H, W) + state (26,) -> fz; held-out R²."""
    torch.manual_seed(seed)

    def tensors(rows):
        img = torch.tensor(np.stack([r["wrist"] for r in rows]), dtype=torch.float32)
        state = torch.tensor(np.stack([r["state_ur5e"] for r in rows]), dtype=torch.float32)
        y = torch.tensor([r["fz"] for r in rows], dtype=torch.float32)
        return img.permute(0, 3, 1, 2) / 255.0, state, y

    img, state, y = tensors(train)
    img_t, state_t, y_t = tensors(test)
    mu, sd = state.mean(0), state.std(0) + 1e-6
    y_mu, y_sd = y.mean(), y.std() + 1e-6
    cnn = torch.nn.Sequential(
        torch.nn.Conv2d(3, 16, 5, stride=2), torch.nn.ReLU(),
        torch.nn.Conv2d(16, 32, 3, stride=2), torch.nn.ReLU(),
        torch.nn.AdaptiveAvgPool2d(4), torch.nn.Flatten(),
    )  # fmt: skip
    head = torch.nn.Sequential(
        torch.nn.Linear(32 * 16 + 26, 64), torch.nn.ReLU(), torch.nn.Linear(64, 1)
    )
    opt = torch.optim.Adam([*cnn.parameters(), *head.parameters()], lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(len(y), (64,), generator=gen)
        pred = head(torch.cat([cnn(img[idx]), (state[idx] - mu) / sd], 1)).squeeze(1)
        loss = torch.nn.functional.mse_loss(pred, (y[idx] - y_mu) / y_sd)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = head(torch.cat([cnn(img_t), (state_t - mu) / sd], 1)).squeeze(1) * y_sd + y_mu
    return float(1 - ((y_t - pred) ** 2).sum() / ((y_t - y_t.mean()) ** 2).sum())


def information_table(task: str, n_train: int, n_test: int, image_size: int) -> dict:
    episodes = collect(task, range(SEED0, SEED0 + n_train + n_test), image_size)
    train = [r for ep in episodes[:n_train] for r in ep]
    test = [r for ep in episodes[n_train:] for r in ep]

    def xy(rows, key):
        x = np.stack([np.atleast_1d(r[key]) for r in rows])
        return x, np.array([r["fz"] for r in rows])

    out = {}
    for name, key, cols in (
        ("ft_ur5e", "ft", slice(None)),
        ("state_ur5e_torques", "state_ur5e", slice(None)),
        ("state_ideal_torques", "state_ideal", slice(None)),
        ("state_without_torques", "state_ideal", NO_TORQUES),
        ("state_target_deflection", "state_target", slice(None)),
        ("stiffness_x_target_dz", "k_dz", slice(None)),
    ):
        (xa, ya), (xb, yb) = xy(train, key), xy(test, key)
        out[name] = ridge_r2(xa[:, cols], ya, xb[:, cols], yb)
    # the fitted slope of fz on K * (target_z - tcp_z): -1 would be the controller's own spring
    (xa, ya) = xy(train, "k_dz")
    slope = np.polyfit(xa[:, 0], ya, 1)[0]
    out["wrist_image_state_probe"] = probe_r2(train, test)
    out["samples"] = {"train": len(train), "test": len(test)}
    out["k_dz_slope"] = float(slope)
    return out


def success_table(task: str, episodes: int) -> dict:
    env = gym.make(env_id_for(task), obs_mode="state")
    env.action_space.seed(0)
    rates = {}
    for strategy in (*env.unwrapped.task.expert_strategies, "random"):
        wins = []
        for seed in range(SEED0, SEED0 + episodes):
            obs, _ = env.reset(seed=seed)
            expert = None if strategy == "random" else env.unwrapped.make_expert(seed, strategy)
            while True:
                action = env.action_space.sample() if expert is None else expert.act(obs)
                obs, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            wins.append(bool(info["is_success"]))
        rates[strategy] = float(np.mean(wins))
    env.close()
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--train-episodes", type=int, default=16)
    parser.add_argument("--test-episodes", type=int, default=4)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--out", default="outputs/benchmarks/force_information.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results, start = {}, time.time()
    for task in args.tasks:
        results[task] = {
            "r2_of_true_fz": information_table(
                task, args.train_episodes, args.test_episodes, args.image_size
            ),
            "success": success_table(task, args.episodes) if args.episodes > 0 else {},
        }
    results["config"] = {**vars(args), "seconds": round(time.time() - start, 1)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2))
    print_tables(results, args.tasks)


def print_tables(results: dict, tasks) -> None:
    keys = [k for k in results[tasks[0]]["r2_of_true_fz"] if k not in ("samples", "k_dz_slope")]
    print("held-out R² of true fz from | " + " | ".join(tasks))
    for key in keys:
        print(f"{key:28s}| " + " | ".join(f"{results[t]['r2_of_true_fz'][key]:.2f}" for t in tasks))
    slopes = " | ".join(f"{results[t]['r2_of_true_fz']['k_dz_slope']:.2f}" for t in tasks)
    print(f"{'fitted fz / (K dz) slope':28s}| {slopes}")
    print()
    for t in tasks:
        if not results[t]["success"]:
            continue
        row = ", ".join(f"{k} {v:.0%}" for k, v in results[t]["success"].items())
        print(f"success on {results['config']['episodes']} seeds from {SEED0}, {t}: {row}")


if __name__ == "__main__":
    main()
