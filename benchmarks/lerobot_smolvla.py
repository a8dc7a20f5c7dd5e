"""LeRobot 0.4.4's own ``SmolVLAPolicy`` at our tiny size, trained on one of our datasets and
evaluated in our env with our protocol (the peer baseline for the ``smolvla`` agent).

Everything on the policy side is LeRobot's: ``LeRobotDataset`` reads the dataset (our v3.0
layout, images inside the parquet), ``make_policy`` builds ``SmolVLAPolicy`` from the dataset's
features, ``make_pre_post_processors`` gives its normalisation (VISUAL identity, STATE and ACTION
mean_std from ``meta/stats.json``) and tokenisation, the config's optimiser / scheduler presets
(AdamW betas (0.9, 0.95), weight decay 1e-10, grad clip 10, cosine decay with warm-up 1000 /
decay 30000 / decay_lr 2.5e-6, scaled down by LeRobot when training is shorter than the decay)
drive training as ``lerobot_train.update_policy`` does. The VLM is a randomly initialised tiny
SmolVLM built into ``<out>/tiny_smolvlm`` (a byte-level BPE tokenizer trained on the three task
instructions plus SmolVLM's special tokens, a SmolVLM processor, a ``SmolVLMConfig`` with a
2-layer 64-wide text model and a 2-layer 32-wide vision encoder, 8 px patches at 64 px,
``scale_factor`` 1: 64 image tokens per camera), trained with the rest
(``freeze_vision_encoder=False``, ``train_expert_only=False``).

Evaluation wraps the policy as an fdvla-gym agent and runs :func:`fdvla_gym.rollout.run_episode`
with :class:`fdvla_gym.evaluate.EpisodeLog` on the eval seeds from 100000 (each episode seeded
with :func:`fdvla_gym.rollout.seed_episode`, as ``fdvla-gym eval`` does), ``force_sensor="none"``,
so its records (success, protective stops) compare with ``fdvla-gym eval``'s.

Setup (LeRobot 0.4.4 pins torch<2.11, so it lives in its own venv beside the system torch 2.13)::

    bash tools/install_peer.sh        # .venv-peer: lerobot + torchvision --no-deps, then .[peer]
    .venv-peer/bin/python benchmarks/lerobot_smolvla.py --data data/pb64 --task PressButton \\
        --steps 6000 --out outputs/peer/pb [--resume] [--episodes 100]

Writes ``<out>/run.json`` (the run's settings), a checkpoint every ``--save-every`` steps under
``<out>/checkpoints/<step>/`` (safetensors weights, optimiser and RNG state; JSON for the rest;
never pickle), and ``<out>/eval.json``. ``--resume`` continues from the last checkpoint with the
same data order and RNG state.

Adaptations (what LeRobot needed here):
- torchvision: PyPI's 0.28.0 wheel (the one paired with torch 2.13) is a CUDA build whose C
  extension cannot load beside the CPU torch, and ``import torchvision`` then fails registering
  a fake kernel for ``torchvision::nms``. :func:`import_torchvision` defines the schemas of the
  two ops it registers without checking (``nms``, ``qnms``) and imports again; the pure-Python
  transforms LeRobot uses work, the C++ ops (unused here) raise if called.
- the dataset's ``observation.force`` / ``observation.force_true`` would become STATE inputs
  of the policy (``dataset_to_policy_features``); the inputs are set to the cameras and
  ``observation.state`` (the sensor-free profile), so the policy never reads force.
- ``SmolVLAConfig`` spells the resize ``resize_imgs_with_padding``.
- one process, one thread: batches are drawn in-process (``num_workers=0``) from a seeded
  per-epoch permutation (LeRobot's loop: a shuffled ``DataLoader``, ``drop_last=False``), which
  makes the data order resumable; gradients are clipped with ``torch.nn.utils.clip_grad_norm_``
  (what ``accelerator.clip_grad_norm_`` does on one CPU process).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")  # everything is local; never wait on the hub

import numpy as np  # noqa: E402

from fdvla_gym.agents.base import Agent  # noqa: E402

INSTALL_HINT = "build the peer venv with `bash tools/install_peer.sh` and run .venv-peer/bin/python"
LEROBOT_VERSION = "0.4.4"
AGENT_NAME = "lerobot_smolvla"
# SmolVLM's special tokens, as SmolVLMProcessor and SmolVLAPolicy look them up on the tokenizer
IMAGE_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}
BASE_TOKENS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>", "<unk>")
IMAGE_PX = 64
# run.json entries that must match for --resume
RESUME_KEYS = ("data", "task", "steps", "batch_size", "lr", "seed", "chunk_size",
               "n_action_steps", "lerobot")  # fmt: skip

_TV_LIBRARY: Any = None  # the torch.library.Library holding the shimmed schemas (kept alive)


# ----------------------------------------------------------------------------- imports


def import_torchvision() -> Any:
    """``import torchvision``; when its C extension cannot load (PyPI's CUDA wheel beside a CPU
    torch) define the schemas of the ops it fake-registers unconditionally and import again."""
    import torch

    try:
        import torchvision

        return torchvision
    except RuntimeError as err:
        if "torchvision::" not in str(err):
            raise
    for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
        del sys.modules[name]
    global _TV_LIBRARY
    _TV_LIBRARY = torch.library.Library("torchvision", "DEF")
    for op in ("nms", "qnms"):
        _TV_LIBRARY.define(f"{op}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    import torchvision

    return torchvision


def require_lerobot() -> str:
    """Import LeRobot (torchvision first); exit with a one-line error when it is missing."""
    try:
        import_torchvision()
        import lerobot
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy  # noqa: F401
    except ImportError as err:
        raise SystemExit(
            f"error: LeRobot {LEROBOT_VERSION} is not importable in {sys.executable} "
            f"({type(err).__name__}: {err}); {INSTALL_HINT}"
        ) from err
    if lerobot.__version__ != LEROBOT_VERSION:
        print(f"warning: lerobot {lerobot.__version__}, this reproduces {LEROBOT_VERSION}",
              file=sys.stderr)  # fmt: skip
    return str(lerobot.__version__)


# ----------------------------------------------------------------------------- tiny SmolVLM


def task_instructions() -> list[str]:
    """The instruction of every fdvla-gym task (the tokenizer's training text)."""
    from fdvla_gym.envs.tasks import clean_whiteboard, insert_plug, press_button

    tasks = (insert_plug.InsertPlugTask, clean_whiteboard.CleanWhiteboardTask,
             press_button.PressButtonTask)  # fmt: skip
    return [t.instruction for t in tasks]


def train_tokenizer(instructions: Sequence[str]) -> Any:
    """A byte-level BPE ``PreTrainedTokenizerFast`` trained on ``instructions`` (as LeRobot feeds
    them: ending in a newline) with SmolVLM's special tokens."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=512, special_tokens=[*BASE_TOKENS, *IMAGE_TOKENS.values()],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False,
    )  # fmt: skip
    tok.train_from_iterator([f"{text}\n" for text in instructions], trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token="<|im_start|>", eos_token="<end_of_utterance>",
        pad_token="<|im_end|>", unk_token="<unk>", extra_special_tokens=dict(IMAGE_TOKENS),
        model_input_names=["input_ids", "attention_mask"], model_max_length=2048,
    )  # fmt: skip


def tiny_smolvlm_config(tokenizer: Any) -> Any:
    """``SmolVLMConfig``: text 2 layers x 64 (4 heads, 2 KV heads, MLP 128), vision 2 layers x 32
    (2 heads, MLP 64, 8 px patches at 64 px), ``scale_factor`` 1 (64 image tokens)."""
    from transformers import SmolVLMConfig

    text = dict(model_type="llama", vocab_size=len(tokenizer), hidden_size=64, num_hidden_layers=2,
                num_attention_heads=4, num_key_value_heads=2, intermediate_size=128, head_dim=16,
                max_position_embeddings=512, pad_token_id=tokenizer.pad_token_id)  # fmt: skip
    vision = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                  intermediate_size=64, patch_size=8, image_size=IMAGE_PX)  # fmt: skip
    return SmolVLMConfig(text_config=text, vision_config=vision, scale_factor=1,
                         image_token_id=tokenizer.image_token_id, vocab_size=len(tokenizer),
                         pad_token_id=tokenizer.pad_token_id)  # fmt: skip


def build_tiny_smolvlm(folder: Path) -> Path:
    """Write tokenizer, SmolVLM processor and config into ``folder`` (kept when it exists)."""
    from transformers import SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    if (folder / "config.json").is_file():
        return folder
    tokenizer = train_tokenizer(task_instructions())
    edge = {"longest_edge": IMAGE_PX}
    processor = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(size=edge, max_image_size=edge,
                                              do_image_splitting=False),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(size=edge, max_image_size=edge),
        image_seq_len=(IMAGE_PX // 8) ** 2,
    )  # fmt: skip
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    processor.save_pretrained(tmp)
    tiny_smolvlm_config(tokenizer).save_pretrained(tmp)
    os.replace(tmp, folder)
    return folder


# ----------------------------------------------------------------------------- policy and data


def load_dataset(data: Path, chunk_size: int) -> Any:
    """``LeRobotDataset`` of ``data`` with ``chunk_size`` future actions per sample."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    fps = json.loads((data / "meta" / "info.json").read_text())["fps"]
    return LeRobotDataset(
        repo_id=f"local/{data.name}",
        root=data,
        delta_timestamps={"action": [i / fps for i in range(chunk_size)]},
    )


def make_config(vlm_dir: Path, dataset: Any, run: Mapping[str, Any]) -> Any:
    """``SmolVLAConfig`` at our tiny size; inputs: the cameras and ``observation.state``."""
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    features = dataset_to_policy_features(dataset.meta.features)
    inputs = {k: f for k, f in features.items()
              if k.startswith("observation.images.") or k == "observation.state"}  # fmt: skip
    return SmolVLAConfig(
        vlm_model_name=str(vlm_dir.resolve()), load_vlm_weights=False, num_vlm_layers=2,
        chunk_size=run["chunk_size"], n_action_steps=run["n_action_steps"],
        resize_imgs_with_padding=(IMAGE_PX, IMAGE_PX), freeze_vision_encoder=False,
        train_expert_only=False, optimizer_lr=run["lr"], device="cpu", input_features=inputs,
        push_to_hub=False,
    )  # fmt: skip


def build_policy(config: Any, dataset: Any) -> tuple[Any, Any, Any]:
    """``(SmolVLAPolicy, preprocessor, postprocessor)`` through LeRobot's factories."""
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    policy = make_policy(config, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    return policy, pre, post


def parameter_counts(policy: Any) -> dict[str, int]:
    """``{"total", "trainable"}`` parameters of the policy."""
    params = list(policy.parameters())
    return {"total": sum(p.numel() for p in params),
            "trainable": sum(p.numel() for p in params if p.requires_grad)}  # fmt: skip


@lru_cache(maxsize=2)
def _epoch_order(n: int, seed: int, epoch: int) -> tuple[int, ...]:
    import torch

    generator = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return tuple(torch.randperm(n, generator=generator).tolist())


def batch_indices(step: int, n: int, batch_size: int, seed: int) -> list[int]:
    """Sample indices of training step ``step``: a seeded permutation per epoch, cut in batches
    of ``batch_size`` with a short last one (a shuffled DataLoader, ``drop_last=False``)."""
    epoch, k = divmod(step, math.ceil(n / batch_size))
    return list(_epoch_order(n, seed, epoch)[k * batch_size : (k + 1) * batch_size])


def load_batch(dataset: Any, indices: Sequence[int]) -> dict[str, Any]:
    from torch.utils.data import default_collate

    return default_collate([dataset[i] for i in indices])


# ----------------------------------------------------------------------------- checkpoints


def checkpoint_root(out: Path) -> Path:
    return out / "checkpoints"


def latest_checkpoint(out: Path) -> Path | None:
    """The complete checkpoint (it has ``training_state.json``) with the highest step."""
    root = checkpoint_root(out)
    done = [p for p in root.glob("[0-9]*") if (p / "training_state.json").is_file()]
    return max(done, key=lambda p: int(p.name)) if done else None


def save_checkpoint(out: Path, step: int, policy: Any, optimizer: Any, scheduler: Any,
                    state: Mapping[str, Any]) -> Path:  # fmt: skip
    """Write ``checkpoints/<step>/`` atomically: weights, optimiser, scheduler, RNG, state."""
    from lerobot.optim.optimizers import save_optimizer_state
    from lerobot.optim.schedulers import save_scheduler_state
    from lerobot.utils.random_utils import save_rng_state
    from safetensors.torch import save_model

    final = checkpoint_root(out) / f"{step:06d}"
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_model(policy, str(tmp / "model.safetensors"))
    save_optimizer_state(optimizer, tmp)
    save_scheduler_state(scheduler, tmp)
    save_rng_state(tmp)
    (tmp / "training_state.json").write_text(json.dumps({"step": step, **state}, indent=2))
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    return final


def load_checkpoint(path: Path, policy: Any, optimizer: Any, scheduler: Any) -> dict[str, Any]:
    """Restore weights, optimiser, scheduler and RNG state; returns ``training_state.json``."""
    from lerobot.optim.optimizers import load_optimizer_state
    from lerobot.optim.schedulers import load_scheduler_state
    from lerobot.utils.random_utils import load_rng_state
    from safetensors.torch import load_model

    load_model(policy, str(path / "model.safetensors"))
    load_optimizer_state(optimizer, path)
    load_scheduler_state(scheduler, path)
    load_rng_state(path)
    return json.loads((path / "training_state.json").read_text())


# ----------------------------------------------------------------------------- training


def run_settings(args: argparse.Namespace, lerobot_version: str) -> dict[str, Any]:
    """What run.json records (and --resume compares, :data:`RESUME_KEYS`)."""
    return {"data": str(Path(args.data).resolve()), "task": args.task, "steps": args.steps,
            "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
            "chunk_size": 16, "n_action_steps": 5, "lerobot": lerobot_version,
            "save_every": args.save_every}  # fmt: skip


def prepare_out(out: Path, run: Mapping[str, Any], resume: bool) -> None:
    """Create ``out`` with run.json; refuse to mix runs (existing checkpoints need --resume,
    --resume needs the same settings)."""
    path = out / "run.json"
    if path.is_file():
        old = json.loads(path.read_text())
        if not resume and latest_checkpoint(out) is not None:
            raise SystemExit(f"error: {out} already holds checkpoints; pass --resume or use "
                             "another --out")  # fmt: skip
        diff = {k: (old.get(k), run[k]) for k in RESUME_KEYS if old.get(k) != run[k]}
        if resume and diff:
            raise SystemExit(f"error: --resume with other settings than {path}: {diff}")
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(dict(run), indent=2))


def train_step(policy: Any, batch: dict[str, Any], optimizer: Any, scheduler: Any,
               clip: float) -> tuple[float, float]:  # fmt: skip
    """``lerobot_train.update_policy`` on one CPU process: forward, backward, clip, step."""
    import torch

    policy.train()
    loss, _ = policy.forward(batch)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
    optimizer.step()
    optimizer.zero_grad()
    scheduler.step()
    return float(loss.item()), float(grad_norm)


def train(out: Path, run: Mapping[str, Any], resume: bool, log_every: int) -> dict[str, Any]:
    """Build the tiny SmolVLA, train it ``run["steps"]`` steps (resuming when asked) and return
    ``{"policy", "pre", "post", "dataset", "state", "params"}``."""
    import torch
    from lerobot.utils.random_utils import set_seed

    torch.set_num_threads(1)
    set_seed(run["seed"])
    dataset = load_dataset(Path(run["data"]), run["chunk_size"])
    config = make_config(build_tiny_smolvlm(out / "tiny_smolvlm"), dataset, run)
    policy, pre, post = build_policy(config, dataset)
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = config.get_scheduler_preset().build(optimizer, run["steps"])
    params = parameter_counts(policy)
    print(f"SmolVLAPolicy: {params['trainable']:,} trainable / {params['total']:,} parameters; "
          f"{len(dataset)} frames, {dataset.num_episodes} episodes", flush=True)  # fmt: skip
    state: dict[str, Any] = {"train_seconds": 0.0, "samples": 0, "log": []}
    last = latest_checkpoint(out) if resume else None
    if last is not None:
        state = load_checkpoint(last, policy, optimizer, scheduler)
        print(f"resumed from {last} (step {state['step']})", flush=True)
    step = int(state.pop("step", 0))
    clip = config.get_optimizer_preset().grad_clip_norm
    while step < run["steps"]:
        started = time.perf_counter()
        indices = batch_indices(step, len(dataset), run["batch_size"], run["seed"])
        loss, grad_norm = train_step(policy, pre(load_batch(dataset, indices)), optimizer,
                                     scheduler, clip)  # fmt: skip
        state["train_seconds"] += time.perf_counter() - started
        state["samples"] += len(indices)
        step += 1
        if step % log_every == 0 or step == run["steps"]:
            _log(state, step, run["steps"], loss, grad_norm, scheduler.get_last_lr()[0])
        if step % run["save_every"] == 0 or step == run["steps"]:
            save_checkpoint(out, step, policy, optimizer, scheduler, state)
    state["step"] = step
    return {"policy": policy, "pre": pre, "post": post, "dataset": dataset, "state": state,
            "params": params}  # fmt: skip


def _log(state: dict[str, Any], step: int, steps: int, loss: float, grad_norm: float,
         lr: float) -> None:  # fmt: skip
    rate = state["samples"] / max(state["train_seconds"], 1e-9)
    entry = {"step": step, "loss": loss, "grad_norm": grad_norm, "lr": lr, "samples_per_s": rate}
    state["log"].append(entry)
    print(f"step {step}/{steps} loss {loss:.4f} grad_norm {grad_norm:.3f} lr {lr:.2e} "
          f"{rate:.1f} samples/s", flush=True)  # fmt: skip


# ----------------------------------------------------------------------------- evaluation


class LeRobotSmolVLAAgent(Agent):
    """A LeRobot ``SmolVLAPolicy`` with its pre/post-processors as an fdvla-gym agent:
    ``act(obs)`` -> ``policy.select_action`` (its chunk queue: ``n_action_steps`` per call)."""

    name = AGENT_NAME
    requires = frozenset({"images", "state", "instruction"})

    def __init__(self, policy: Any, pre: Any, post: Any, cameras: Sequence[str]) -> None:
        self.policy, self.pre, self.post = policy, pre, post
        self.cameras = tuple(cameras)

    def reset(self, seed: int | None = None) -> None:
        """Empty the action queue (the global RNGs are seeded by the episode runner)."""
        self.policy.reset()

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """(7,) float32 in [-1, 1] for one env observation."""
        import torch

        with torch.no_grad():
            batch = self.pre(obs_to_lerobot_batch(obs, self.cameras))
            action = self.post(self.policy.select_action(batch))
        return np.clip(action.reshape(-1).numpy(), -1.0, 1.0).astype(np.float32)


def obs_to_lerobot_batch(obs: Mapping[str, Any], cameras: Sequence[str]) -> dict[str, Any]:
    """An env observation as a LeRobot batch of one, in the dataset's format: images (1, 3, H, W)
    float in [0, 1], ``observation.state`` (1, S), ``task`` [instruction] (what
    ``fdvla_gym.agents.vla.policy.obs_to_batch`` gives, without force)."""
    import torch

    batch: dict[str, Any] = {
        "task": [str(obs["instruction"])],
        "observation.state": torch.as_tensor(np.asarray(obs["state"], dtype=np.float32))[None],
    }
    for cam in cameras:
        image = torch.from_numpy(np.ascontiguousarray(obs["images"][cam]))
        batch[f"observation.images.{cam}"] = image.permute(2, 0, 1)[None].float() / 255.0
    return batch


def preload_eval_modules() -> None:
    """Import the env and evaluation code now, so that a long training run evaluates with the
    code it started with."""
    import fdvla_gym.agent_env  # noqa: F401
    import fdvla_gym.envs.tasks  # noqa: F401
    import fdvla_gym.evaluate  # noqa: F401
    import fdvla_gym.rollout  # noqa: F401


def dataset_profile(data: Path) -> dict[str, Any]:
    """Cameras, image size, joint-torque profile and state names recorded in ``info.json``."""
    info = json.loads((data / "meta" / "info.json").read_text())
    prefix = "observation.images."
    cameras = [k[len(prefix) :] for k in info["features"] if k.startswith(prefix)]
    size = int(info["features"][prefix + cameras[0]]["shape"][0])
    extra = info.get("fdvla_gym", {})
    return {"cameras": cameras, "image_size": size,
            "joint_torque": extra.get("joint_torque", "ur5e"),
            "state_names": extra.get("state_names")}  # fmt: skip


def run_eval_episodes(agent: Agent, task: str, seeds: Sequence[int],
                      profile: Mapping[str, Any]) -> list[dict[str, Any]]:  # fmt: skip
    """:func:`fdvla_gym.evaluate.seeded_episodes` (what ``fdvla-gym eval`` runs per seed) in the
    env ``fdvla-gym eval`` would make: ``force_sensor="none"``, default appearance, the
    dataset's camera size and joint-torque profile."""
    from fdvla_gym.agent_env import import_pybullet_quietly, make_env
    from fdvla_gym.agents.base import check_state_layout
    from fdvla_gym.evaluate import seeded_episodes
    from fdvla_gym.rollout import Subscriber

    class Progress(Subscriber):
        def __init__(self) -> None:
            self.done, self.wins = 0, 0

        def on_episode_end(self, result: Any) -> None:
            self.done += 1
            self.wins += bool(result.final_info["is_success"])
            if self.done % 10 == 0 or self.done == len(seeds):
                print(f"eval {self.done}/{len(seeds)}: {self.wins} successes", flush=True)

    import_pybullet_quietly()
    env = make_env(task, None, obs_mode="rgb", image_size=profile["image_size"],
                   appearance="default", force_sensor="none",
                   joint_torque=profile["joint_torque"])  # fmt: skip
    try:
        if profile["state_names"]:
            check_state_layout(AGENT_NAME, profile["state_names"], env.unwrapped.state_names)
        return seeded_episodes(env, agent, seeds, profile["image_size"],
                               subscribers=[Progress()])  # fmt: skip
    finally:
        env.close()


def eval_report(records: list[dict[str, Any]], task: str, trained: Mapping[str, Any],
                run: Mapping[str, Any]) -> dict[str, Any]:  # fmt: skip
    """eval.json: success count and Wilson interval, protective stops, training facts and the
    per-episode records (``fdvla-gym eval``'s keys where they mean the same)."""
    from fdvla_gym.evaluate import wilson_interval

    wins = sum(r["success"] for r in records)
    low, high = wilson_interval(wins, len(records))
    state = trained["state"]
    return {
        "agent": f"lerobot-{run['lerobot']} SmolVLAPolicy (tiny SmolVLM)", "task": task,
        "appearance": "default", "force_sensor": "none", "episodes": len(records),
        "successes": wins, "success_rate": wins / len(records), "wilson_95": [low, high],
        "seed_start": records[0]["seed"], "image_size": records[0]["image_size"],
        "protective_stops": sum(bool(r["metrics"].get("protective_stop")) for r in records),
        "trainable_params": trained["params"]["trainable"],
        "total_params": trained["params"]["total"], "train_steps": state["step"],
        "batch_size": run["batch_size"], "lr": run["lr"],
        "train_samples_per_s": state["samples"] / max(state["train_seconds"], 1e-9),
        "final_loss": state["log"][-1]["loss"] if state["log"] else None,
        "success_by_seed": {str(r["seed"]): r["success"] for r in records},
        "per_episode": records,
    }  # fmt: skip


# ----------------------------------------------------------------------------- CLI


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--data", default="data/pb64", help="LeRobot v3.0 dataset directory")
    p.add_argument("--task", default="PressButton", help="env task to evaluate on")
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--out", default="outputs/peer/pb", help="run directory")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument("--episodes", type=int, default=100, help="eval episodes (0: no eval)")
    p.add_argument("--seed-start", type=int, default=100_000, help="first eval seed")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-every", type=int, default=1000)
    p.add_argument("--log-every", type=int, default=100)
    p.add_argument("--check", action="store_true", help="only check that LeRobot imports")
    args = p.parse_args(argv)
    for name in ("steps", "batch_size", "save_every", "log_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.episodes < 0:
        p.error("--episodes must be >= 0")
    return args


def main(argv: Sequence[str] | None = None) -> dict[str, Any] | None:
    """Train (or resume), evaluate, write ``<out>/eval.json``; returns the report."""
    args = parse_args(argv)
    version = require_lerobot()
    if args.check:
        import torch
        import torchvision
        import transformers

        print(f"lerobot {version}, torch {torch.__version__}, torchvision "
              f"{torchvision.__version__}, transformers {transformers.__version__}")  # fmt: skip
        return None
    if not (Path(args.data) / "meta" / "info.json").is_file():
        raise SystemExit(f"error: --data {args.data} is not a LeRobot dataset (no meta/info.json)")
    preload_eval_modules()
    out, run = Path(args.out), run_settings(args, version)
    prepare_out(out, run, args.resume)
    trained = train(out, run, args.resume, args.log_every)
    if args.episodes == 0:
        return None
    profile = dataset_profile(Path(run["data"]))
    agent = LeRobotSmolVLAAgent(trained["policy"], trained["pre"], trained["post"],
                                profile["cameras"])  # fmt: skip
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    started = time.perf_counter()
    records = run_eval_episodes(agent, args.task, seeds, profile)
    report = eval_report(records, args.task, trained, run)
    report["eval_wall_time_s"] = time.perf_counter() - started
    (out / "eval.json").write_text(json.dumps(report, indent=2))
    low, high = report["wilson_95"]
    print(f"{AGENT_NAME} on {args.task} (force_sensor=none): {report['successes']}/"
          f"{report['episodes']} = {report['success_rate']:.1%} (95% CI {low:.1%}-{high:.1%}), "
          f"{report['protective_stops']} protective stops, {report['trainable_params']:,} "
          f"trainable params, {report['train_samples_per_s']:.1f} train samples/s "
          f"-> {out / 'eval.json'}")  # fmt: skip
    return report


if __name__ == "__main__":
    main()
