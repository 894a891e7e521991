"""Train a small MemVLN policy on MiniWorld (behaviour cloning of the oracle expert, then DAgger).

    python -m tools.train_miniworld --out DIR [--seed 0] [--episodes N] [--dagger-rounds K]
                                    [--epochs E] [--threads T] [--rooms-twins] [--quick]

Every decision is built by ReferencePolicy.build_inputs (episodic memory + SequenceAssembler +
preprocessing), so training sees exactly the sequence inference builds. At collection time the
token ids, M-RoPE positions and the (frame, tier resolution) of every visual span are cached with
the episode's frames (uint8); pixel patches are rebuilt from them per batch with the same
preprocess_frame. Objective (paper): cross-entropy over the ten action-token logits of the last
position, the softmax restricted to those ten tokens. Seeds: training episodes come from
TRAIN_SEED_START upwards, validation (model selection) from VAL_SEED_START; the held-out
evaluation seeds 0-99 are never touched here.

Writes into --out: checkpoint/ (atomically: temp dir, then rename), train_log.jsonl (one JSON
object per event) and summary.json. The last line of stdout is one JSON object.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import random
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from memvln_edge.actions import to_low_level
from memvln_edge.errors import MemVLNError
from memvln_edge.metrics import aggregate, run_episode
from memvln_edge.preprocess import preprocess_frame
from memvln_edge.reference import ReferencePolicy
from memvln_edge.sim import expert_mid_level_action, make_env, make_episodes
from memvln_edge.sim.scenes import retarget
from memvln_edge.spec import MemVLNSpec, PyramidConfig
from memvln_export import tiny

FAMILIES = ("hallway", "rooms")
TRAIN_SEED_START = 1000
VAL_SEED_START = 5000
HELD_OUT = range(0, 100)  # evaluation seeds: asserted disjoint from everything used here
TOKENIZER_FILES = (
    "tokenizer.json",
    "tokenizer_config.json",
    "preprocessor_config.json",
    "memvln.json",
)

# The shipped size. Pyramid 2/2/4 frames at 96/64/32 px: 2*9 + 2*4 + 4*1 = 30 visual tokens, so a
# decision is about 90 tokens and a CPU step stays in milliseconds; 96 px is enough to tell the
# five object colours apart a room away, and 8 frames cover the last 8 decisions (up to 6 m or
# 360 deg of motion), enough to remember a target seen while turning.
MINIWORLD_SIZE = tiny.CheckpointSize(
    vision=tiny.vision_config(
        depth=3,
        hidden_size=96,
        intermediate_size=192,
        num_heads=3,
        out_hidden_size=128,
        num_position_embeddings=64,
        deepstack_visual_indexes=[1, 2],
    ),
    text=tiny.text_config(
        10000.0,
        [8, 4, 4],
        hidden_size=128,
        intermediate_size=384,
        num_hidden_layers=4,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=32,
        max_position_embeddings=2048,
    ),
    pyramid=PyramidConfig(counts=(2, 2, 4), resolutions=(96, 64, 32)),
    bpe_vocab=600,
)
SIZE_NAME = "miniworld"
# A short prompt (the template is a checkpoint field, memvln.json "prompt"): the default chat
# template is ~80 tokens of boilerplate that a from-scratch model gains nothing from, and on two
# shared CPU cores the sequence length is the training time.
MINIWORLD_PROMPT = "Instruction: {instruction}\nObservations: {frames}\nAction:"


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    episodes: int = 250  # expert episodes per family
    dagger_rounds: int = 2
    dagger_episodes: int = 100  # learner episodes per family per DAgger round
    epochs: int = 3  # passes over each round's new samples (drawn from the aggregate)
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 50
    max_decisions: int = 40  # per collected episode
    val_episodes: int = 20  # per family
    val_max_steps: int = 200  # low-level steps
    val_every: int = 300  # optimisation steps between validations (0: once per round)
    threads: int = 1  # 2 only on an otherwise idle machine: OpenMP stalls when cores are shared
    rooms_twins: bool = False  # add each rooms scene's counterfactual twins (other targets)
    init: str | None = None  # start from this checkpoint's weights instead of a random init
    families: tuple[str, ...] = FAMILIES  # families collected for training (validation: all)
    rooms_factor: float = 1.0  # rooms episodes (expert and per DAgger round) = factor x the counts
    patch_embed: str = "conv"  # "linear": the same patch embedding as one GEMM (faster on CPU)
    vision_attention: str = "loop"  # "batched": one SDPA call per image size (faster on CPU)
    seed_start: int = TRAIN_SEED_START  # first training episode seed of each family
    quick: bool = False

    @property
    def frame_resolution(self) -> int:
        return max(MINIWORLD_SIZE.pyramid.resolutions)


@dataclass
class Sample:
    """One decision: cached sequence, the store indices of its frames at their tiers, the label."""

    input_ids: np.ndarray  # int32 [L]
    position_ids: np.ndarray  # int32 [3, L]
    frames: tuple[tuple[int, int], ...]  # (index into the frame store, tier resolution)
    label: int


class FrameStore:
    """All collected frames (uint8 HxWx3), addressed by a global index."""

    def __init__(self) -> None:
        self.frames: list[np.ndarray] = []

    def add(self, frame: np.ndarray) -> int:
        self.frames.append(np.ascontiguousarray(frame, dtype=np.uint8).copy())
        return len(self.frames) - 1


# --------------------------------------------------------------------------------------------
# Collection
# --------------------------------------------------------------------------------------------


def collect_episode(
    env, policy: ReferencePolicy, episode, store: FrameStore, choose, max_decisions: int
) -> list[Sample]:
    """Roll out one episode; every visited decision state is labelled by the expert.

    ``choose(inputs, label) -> action id`` picks the executed action (expert, learner or a
    mixture). A STOP the expert disagrees with is replaced by the expert's action so the
    rollout keeps visiting (and labelling) states; the episode ends on an executed STOP.
    """
    policy.reset(episode.instruction)
    frame = env.reset(episode)
    keys: list[int] = []  # episode frame index -> store index
    samples: list[Sample] = []
    for _ in range(max_decisions):
        keys.append(store.add(frame))
        inputs, seq = policy.build_inputs(frame)
        label = expert_mid_level_action(env, episode)
        samples.append(
            Sample(
                seq.input_ids.astype(np.int32),
                seq.position_ids.astype(np.int32),
                tuple((keys[s.frame], s.resolution) for s in seq.frames),
                label,
            )
        )
        action = choose(inputs, label)
        if action == 0 and label != 0:
            action = label
        if action == 0:
            break
        for low in to_low_level(action):
            result = env.step(low)
        frame = result.frame
    return samples


def learner_action(model, action_ids: torch.Tensor, inputs: dict) -> int:
    with torch.inference_mode():
        out = model(**inputs, logits_to_keep=1)
    return int(torch.argmax(out.logits[0, -1, action_ids]))


def collect(
    env,
    policy,
    episodes,
    store,
    model,
    action_ids,
    beta: float,
    rng: random.Random,
    max_decisions: int,
    desc: str,
) -> list[Sample]:
    """Roll out episodes with the mixture policy: expert with probability beta, else learner."""

    def choose(inputs, label):
        if beta >= 1.0 or rng.random() < beta:
            return label
        return learner_action(model, action_ids, inputs)

    samples: list[Sample] = []
    model.eval()
    for ep in tqdm(episodes, desc=desc, leave=False, dynamic_ncols=True):
        samples.extend(collect_episode(env, policy, ep, store, choose, max_decisions))
    return samples


# --------------------------------------------------------------------------------------------
# Batches and the objective
# --------------------------------------------------------------------------------------------


def collate(batch: list[Sample], store: FrameStore, vision, pad_id: int) -> dict[str, torch.Tensor]:
    """Left-pad to the longest sequence so the last position is every sample's last token."""
    length = max(len(s.input_ids) for s in batch)
    ids = np.full((len(batch), length), pad_id, dtype=np.int64)
    pos = np.zeros((3, len(batch), length), dtype=np.int64)
    mask = np.zeros((len(batch), length), dtype=np.int64)
    patches, grids = [], []
    for b, s in enumerate(batch):
        n = len(s.input_ids)
        ids[b, length - n :] = s.input_ids
        pos[:, b, length - n :] = s.position_ids
        mask[b, length - n :] = 1
        for key, res in s.frames:
            p, grid = preprocess_frame(store.frames[key], res, vision)
            patches.append(p)
            grids.append(grid)
    return {
        "input_ids": torch.from_numpy(ids),
        "position_ids": torch.from_numpy(pos),
        "attention_mask": torch.from_numpy(mask),
        "pixel_values": torch.from_numpy(np.concatenate(patches)),
        "image_grid_thw": torch.tensor(grids),
        "labels": torch.tensor([s.label for s in batch]),
    }


def action_loss(model, batch: dict[str, torch.Tensor], action_ids: torch.Tensor):
    """Cross-entropy over the ten action-token logits of the last position; returns (loss, acc)."""
    labels = batch["labels"]
    inputs = {k: v for k, v in batch.items() if k != "labels"}
    logits = model(**inputs, logits_to_keep=1).logits[:, -1][:, action_ids]
    loss = F.cross_entropy(logits, labels)
    acc = (logits.argmax(-1) == labels).float().mean()
    return loss, acc


def optimisation_step(model, opt, batch: dict[str, torch.Tensor], action_ids, step: int):
    """One step of the objective: loss, backward, clip at 1.0, AdamW; returns (loss, acc)."""
    loss, acc = action_loss(model, batch, action_ids)
    if not torch.isfinite(loss):
        raise RuntimeError(f"loss is {loss.item()} at step {step}")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    return loss, acc


def lr_at(step: int, total: int, cfg: TrainConfig) -> float:
    """Linear warmup, then cosine decay to 10% of the peak."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def validate(envs, policy: ReferencePolicy, val_eps: dict, max_steps: int) -> dict[str, float]:
    """SR / SPL per family on the validation seeds (greedy learner)."""
    policy.model.eval()
    out = {}

    def act(frame):
        return to_low_level(policy.step(frame).action_id)

    for fam, eps in val_eps.items():
        runs = []
        for ep in eps:
            policy.reset(ep.instruction)
            runs.append(run_episode(envs[fam], ep, act, max_steps).metrics)
        agg = aggregate(runs)
        out[f"{fam}_sr"], out[f"{fam}_spl"] = agg["sr"], agg["spl"]
    out["mean_sr"] = float(np.mean([out[f"{f}_sr"] for f in val_eps]))
    return out


# --------------------------------------------------------------------------------------------
# Checkpoint writing
# --------------------------------------------------------------------------------------------


def write_checkpoint(model, init_dir: Path, out: Path) -> Path:
    """Save weights (fp32 safetensors) and the init checkpoint's tokenizer/spec files atomically."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    tmp.chmod(0o755)
    try:
        model.save_pretrained(tmp)
        for name in TOKENIZER_FILES:
            shutil.copyfile(init_dir / name, tmp / name)
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


# --------------------------------------------------------------------------------------------
# Main loop
# --------------------------------------------------------------------------------------------


def linear_patch_embed(model) -> None:
    """Compute the vision patch embedding as one GEMM instead of a stride = kernel Conv3d.

    The same function (each patch is exactly one kernel window, so the Conv3d is a matrix
    product), a different summation order: weights differ from a conv run in the last float
    bits and then diverge, so a run's command must say which it used. The parameters keep the
    Conv3d's shape, and the checkpoint is unchanged in format. Speed: docs/training.md.
    """
    embed = model.model.visual.patch_embed
    proj = embed.proj

    def forward(hidden_states: torch.Tensor) -> torch.Tensor:
        weight = proj.weight
        x = hidden_states.reshape(-1, weight[0].numel()).to(weight.dtype)
        return F.linear(x, weight.reshape(weight.shape[0], -1), proj.bias)

    embed.forward = forward


def batched_vision_attention(model) -> None:
    """Run the vision attention of all same-size images of a batch as one SDPA call.

    transformers' non-flash path calls SDPA once per image (a Python loop over 256 images per
    32-decision batch here); images of one pyramid tier have the same patch count, so they
    stack into one (images, heads, patches, head_dim) call. Same function (attention never
    crosses images in either); SDPA's kernel may round differently for a batch than for one
    image, so, like ``linear_patch_embed``, a run's command says which it used. Always SDPA,
    as the trainer's fp32 CPU model uses (an eager bf16 model would round differently again).
    Speed: docs/training.md.
    """
    from transformers.models.qwen3_vl.modeling_qwen3_vl import apply_rotary_pos_emb_vision

    for block in model.model.visual.blocks:
        attn = block.attn

        def forward(hidden_states, cu_seqlens, position_embeddings=None, _attn=attn, **kwargs):
            n = hidden_states.shape[0]
            heads = _attn.num_heads
            qkv = _attn.qkv(hidden_states).reshape(n, 3, heads, -1)
            q, k, v = qkv.permute(1, 0, 2, 3).unbind(0)
            cos, sin = position_embeddings
            q, k = apply_rotary_pos_emb_vision(q, k, cos, sin)
            starts = cu_seqlens[:-1].tolist()
            lengths = (cu_seqlens[1:] - cu_seqlens[:-1]).tolist()
            groups: dict[int, list[int]] = {}
            for start, length in zip(starts, lengths, strict=True):
                groups.setdefault(length, []).append(start)
            order, outs = [], []
            dev = hidden_states.device
            for length, group in groups.items():
                idx = torch.tensor(group, device=dev)[:, None] + torch.arange(length, device=dev)
                idx = idx.reshape(-1)
                qg, kg, vg = (
                    t.index_select(0, idx).reshape(len(group), length, heads, -1).transpose(1, 2)
                    for t in (q, k, v)
                )
                o = F.scaled_dot_product_attention(qg, kg, vg, scale=_attn.scaling)
                outs.append(o.transpose(1, 2).reshape(len(group) * length, -1))
                order.append(idx)
            merged = outs[0]  # one size: its images are already in order
            if len(outs) > 1:
                merged = torch.cat(outs).index_select(0, torch.argsort(torch.cat(order)))
            return _attn.proj(merged)

        attn.forward = forward


def apply_speed_options(model, patch_embed: str, vision_attention: str) -> None:
    """The trainer's `--patch-embed` / `--vision-attention` choices (also tools/bench_train_step)."""
    if patch_embed == "linear":
        linear_patch_embed(model)
    if vision_attention == "batched":
        batched_vision_attention(model)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class Logger:
    def __init__(self, path: Path) -> None:
        self.path = path
        path.write_text("", encoding="utf-8")

    def __call__(self, event: str, **fields) -> None:
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"event": event, **fields}) + "\n")


def episode_plan(cfg: TrainConfig) -> dict[str, dict[str, range]]:
    """Seed ranges per family: expert, each DAgger round, validation. Disjoint from HELD_OUT."""
    plan = {}
    for fam in FAMILIES:
        factor = cfg.rooms_factor if fam == "rooms" else 1.0
        n_expert, n_dagger = round(cfg.episodes * factor), round(cfg.dagger_episodes * factor)
        start = cfg.seed_start
        ranges = {"expert": range(start, start + n_expert)}
        start += n_expert
        for r in range(cfg.dagger_rounds):
            ranges[f"dagger{r + 1}"] = range(start, start + n_dagger)
            start += n_dagger
        if start > VAL_SEED_START:
            raise MemVLNError(
                f"training seeds reach {start}; expected them below the validation seeds "
                f"{VAL_SEED_START} (use fewer --episodes or --dagger-rounds)"
            )
        ranges["val"] = range(VAL_SEED_START, VAL_SEED_START + cfg.val_episodes)
        for name, rg in ranges.items():
            assert not set(rg) & set(HELD_OUT), f"{fam} {name} overlaps the held-out seeds"
        plan[fam] = ranges
    return plan


def with_twins(episodes: list) -> list:
    """Each rooms episode followed by its valid counterfactual twins (same scene and start, each
    other object as the target, `retarget`): identical first frames under different instructions,
    so the action loss can only be fitted by reading the instruction."""
    out = []
    for ep in episodes:
        out.append(ep)
        for t in range(len(ep.scene.objects)):
            if t != ep.scene.target:
                twin = retarget(ep, t)
                if twin is not None:
                    out.append(twin)
    return out


def _check_init(src: Path, spec: MemVLNSpec) -> None:
    """--init must be a checkpoint made by this tool (same pyramid and prompt)."""
    from memvln_edge.checkpoint import load_checkpoint
    from memvln_edge.errors import CheckpointError

    try:
        ckpt = load_checkpoint(src)  # the contract's checks: one line on a bad checkpoint
    except CheckpointError as exc:
        raise MemVLNError(f"--init: {exc}") from None
    if ckpt.spec.pyramid != spec.pyramid or ckpt.spec.prompt != spec.prompt:
        raise MemVLNError(
            f"--init {src}: pyramid {ckpt.spec.pyramid.as_dict()} / prompt {ckpt.spec.prompt!r}; "
            f"expected this trainer's {spec.pyramid.as_dict()} / {spec.prompt!r}"
        )


def train(cfg: TrainConfig, out: Path) -> dict:
    # Everything that can be wrong with the input is checked before --out is touched.
    spec = MemVLNSpec(pyramid=MINIWORLD_SIZE.pyramid, prompt=MINIWORLD_PROMPT)
    plan = episode_plan(cfg)
    if cfg.init:
        _check_init(Path(cfg.init), spec)
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    out.mkdir(parents=True, exist_ok=True)
    log = Logger(out / "train_log.jsonl")
    log("config", **asdict(cfg), size=SIZE_NAME, pyramid=MINIWORLD_SIZE.pyramid.as_dict())
    t_start = time.perf_counter()

    tiny.SIZES.setdefault(SIZE_NAME, MINIWORLD_SIZE)
    work = Path(tempfile.mkdtemp(prefix=".init.", dir=out))
    try:
        if cfg.init:
            init_dir = Path(shutil.copytree(cfg.init, work / "init"))
        else:
            init_dir = tiny.make_checkpoint(work / "init", SIZE_NAME, seed=cfg.seed)
            tiny.write_json(init_dir / "memvln.json", spec.as_dict())
        policy = ReferencePolicy(init_dir, dtype="fp32", device="cpu")
        model = policy.model
        apply_speed_options(model, cfg.patch_embed, cfg.vision_attention)
        n_params = sum(p.numel() for p in model.parameters())
        log("model", parameters=n_params)
        action_ids = policy.action_ids
        pad_id = policy.ckpt.tokenizer.token_to_id("<|endoftext|>")
        vision = policy.ckpt.vision

        res = cfg.frame_resolution
        envs = {fam: make_env(f"miniworld:{fam}", res)[0] for fam in FAMILIES}
        val_eps = {fam: make_episodes(fam, plan[fam]["val"]) for fam in FAMILIES}
        store = FrameStore()
        rng = random.Random(cfg.seed)
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

        data: list[Sample] = []
        best = {"mean_sr": -1.0}
        best_state = None
        step = 0
        history = []
        rounds = ["expert"] + [f"dagger{r + 1}" for r in range(cfg.dagger_rounds)]
        if cfg.init:  # the starting point competes too: fine-tuning never ships a worse model
            best, best_state = _validate_and_keep(
                envs, policy, val_eps, cfg, 0, "init", log, best, best_state, history, t_start
            )
            model.train()
        for r, name in enumerate(rounds):
            beta = 1.0 if r == 0 else 0.5**r  # DAgger mixture: 1, 0.5, 0.25, ...
            t0 = time.perf_counter()
            new = []
            for fam in cfg.families:
                eps = make_episodes(fam, plan[fam][name])
                if cfg.rooms_twins and fam == "rooms":
                    eps = with_twins(eps)
                new.extend(
                    collect(
                        envs[fam],
                        policy,
                        eps,
                        store,
                        model,
                        action_ids,
                        beta,
                        rng,
                        cfg.max_decisions,
                        f"{name} {fam} beta={beta:.2f}",
                    )
                )
            data.extend(new)
            log(
                "collect",
                round=name,
                beta=beta,
                new_samples=len(new),
                total_samples=len(data),
                frames=len(store.frames),
                seconds=round(time.perf_counter() - t0, 1),
                label_hist=np.bincount([s.label for s in new], minlength=10).tolist(),
            )

            # A round takes `epochs` passes' worth of the NEW samples, drawn from the whole
            # aggregate (DAgger's dataset union), so later rounds cost what the first one did.
            total = 1 if cfg.quick else cfg.epochs * math.ceil(len(new) / cfg.batch_size)
            round_step = 0
            model.train()
            bar = tqdm(total=total, desc=f"train {name}", dynamic_ncols=True)
            losses, accs = [], []
            while round_step < total:
                order = list(range(len(data)))
                rng.shuffle(order)
                for i in range(0, len(order), cfg.batch_size):
                    if round_step >= total:
                        break
                    batch = collate(
                        [data[j] for j in order[i : i + cfg.batch_size]], store, vision, pad_id
                    )
                    for g in opt.param_groups:
                        g["lr"] = lr_at(round_step, total, cfg)
                    loss, acc = optimisation_step(model, opt, batch, action_ids, step)
                    losses.append(loss.item())
                    accs.append(acc.item())
                    step += 1
                    round_step += 1
                    bar.update(1)
                    bar.set_postfix(
                        loss=f"{np.mean(losses[-50:]):.3f}",
                        acc=f"{np.mean(accs[-50:]):.2f}",
                        val=f"{best['mean_sr']:.2f}",
                    )
                    if step % 50 == 0:
                        log(
                            "train",
                            step=step,
                            round=name,
                            loss=float(np.mean(losses[-50:])),
                            acc=float(np.mean(accs[-50:])),
                            lr=opt.param_groups[0]["lr"],
                            seconds=round(time.perf_counter() - t_start, 1),
                        )
                    if cfg.val_every and step % cfg.val_every == 0 and round_step < total:
                        best, best_state = _validate_and_keep(
                            envs,
                            policy,
                            val_eps,
                            cfg,
                            step,
                            name,
                            log,
                            best,
                            best_state,
                            history,
                            t_start,
                        )
                        model.train()
            bar.close()
            log(
                "round",
                round=name,
                steps=round_step,
                loss=float(np.mean(losses)),
                final_loss=float(np.mean(losses[-50:])),
                acc=float(np.mean(accs[-50:])),
            )
            best, best_state = _validate_and_keep(
                envs, policy, val_eps, cfg, step, name, log, best, best_state, history, t_start
            )
            model.train()

        model.load_state_dict(best_state)
        model.eval()
        ckpt_dir = write_checkpoint(model, init_dir, out / "checkpoint")
        for env in envs.values():
            env.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)

    from memvln_edge.checkpoint import load_checkpoint
    from memvln_edge.hostinfo import host_description

    summary = {
        "checkpoint": str(ckpt_dir),
        "digest": load_checkpoint(ckpt_dir).digest(),
        "parameters": n_params,
        "samples": len(data),
        "steps": step,
        "best_val": best,
        "val_curve": history,
        "seconds": round(time.perf_counter() - t_start, 1),
        "final_loss": float(np.mean(losses[-50:])),
        "host": host_description(),
        "torch_threads": cfg.threads,
    }
    log("done", **summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary


def _validate_and_keep(
    envs, policy, val_eps, cfg, step, name, log, best, best_state, history, t_start
):
    t0 = time.perf_counter()
    val = validate(envs, policy, val_eps, cfg.val_max_steps)
    val.update(step=step, round=name, seconds=round(time.perf_counter() - t0, 1))
    history.append(val)
    log("val", **val, elapsed=round(time.perf_counter() - t_start, 1))
    tqdm.write(
        f"val step {step} ({name}): "
        + ", ".join(f"{k}={v:.2f}" for k, v in val.items() if k.endswith("_sr"))
    )
    # >= keeps the later (more trained, more DAgger data) model on ties.
    if best_state is None or val["mean_sr"] >= best["mean_sr"]:
        best = dict(val)
        best_state = copy.deepcopy(policy.model.state_dict())
    return best, best_state


QUICK = dict(
    episodes=2,
    dagger_rounds=1,
    dagger_episodes=1,
    epochs=1,
    batch_size=2,
    warmup_steps=1,
    max_decisions=4,
    val_episodes=1,
    val_max_steps=6,
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    d = TrainConfig()
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument(
        "--episodes", type=int, default=d.episodes, help="expert episodes per family"
    )
    parser.add_argument("--dagger-rounds", type=int, default=d.dagger_rounds)
    parser.add_argument(
        "--dagger-episodes",
        type=int,
        default=d.dagger_episodes,
        help="learner episodes per family per DAgger round",
    )
    parser.add_argument(
        "--epochs",
        type=int,
        default=d.epochs,
        help="passes over each round's new samples per round",
    )
    parser.add_argument("--batch-size", type=int, default=d.batch_size)
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--val-episodes", type=int, default=d.val_episodes)
    parser.add_argument("--val-every", type=int, default=d.val_every)
    parser.add_argument("--threads", type=int, default=d.threads)
    parser.add_argument(
        "--init",
        default=None,
        help="fine-tune this checkpoint (made by this tool) instead of "
        "training from a random init; it is validated first and kept if nothing beats it",
    )
    parser.add_argument(
        "--seed-start",
        type=int,
        default=d.seed_start,
        help=f"first training episode seed (default {TRAIN_SEED_START}; below the validation "
        f"seeds {VAL_SEED_START}, never in the held-out 0-99)",
    )
    parser.add_argument(
        "--families",
        default=",".join(FAMILIES),
        help="comma list of families to collect training episodes from (validation uses all)",
    )
    parser.add_argument(
        "--rooms-twins",
        action="store_true",
        help="also train on each rooms scene with its other objects as the target (same start, "
        "another instruction): penalises ignoring the instruction",
    )
    parser.add_argument(
        "--rooms-factor",
        type=float,
        default=d.rooms_factor,
        help="rooms episodes per round = this x --episodes / --dagger-episodes (the family "
        "where the instruction decides the goal; default 1)",
    )
    parser.add_argument(
        "--patch-embed",
        choices=("conv", "linear"),
        default=d.patch_embed,
        help="vision patch embedding in training: conv (transformers' Conv3d, what runs 1-6 "
        "used) or linear (the same product as one GEMM, faster on CPU; other float rounding)",
    )
    parser.add_argument(
        "--vision-attention",
        choices=("loop", "batched"),
        default=d.vision_attention,
        help="vision attention in training, collection and validation: loop (transformers' "
        "one SDPA call per image, what runs 1-7 used) or batched (one call per image size, "
        "faster on CPU; other float rounding)",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="two optimisation steps (expert round + one DAgger round) on a handful of short episodes",
    )
    args = parser.parse_args(argv)
    fields = {
        k: getattr(args, k)
        for k in (
            "seed",
            "episodes",
            "dagger_rounds",
            "dagger_episodes",
            "epochs",
            "batch_size",
            "lr",
            "val_episodes",
            "val_every",
            "threads",
            "rooms_twins",
            "rooms_factor",
            "patch_embed",
            "vision_attention",
            "init",
            "seed_start",
            "quick",
        )
    }
    if args.seed_start < HELD_OUT.stop:
        print(
            f"error: --seed-start {args.seed_start}; expected >= {HELD_OUT.stop} (seeds "
            f"{HELD_OUT.start}-{HELD_OUT.stop - 1} are held out for evaluation)",
            file=sys.stderr,
        )
        return 2
    fields["families"] = tuple(f.strip() for f in args.families.split(",") if f.strip())
    if not fields["families"] or set(fields["families"]) - set(FAMILIES):
        print(
            f"error: --families {args.families!r}; expected a comma list of {', '.join(FAMILIES)}",
            file=sys.stderr,
        )
        return 2
    if not (math.isfinite(args.rooms_factor) and 0 < args.rooms_factor <= 20):
        print(
            f"error: --rooms-factor {args.rooms_factor}; expected a number in (0, 20]",
            file=sys.stderr,
        )
        return 2
    if args.quick:
        fields.update(QUICK)
    for k in ("episodes", "epochs", "batch_size", "threads", "val_episodes"):
        if fields[k] < 1:
            print(f"error: --{k.replace('_', '-')} = {fields[k]}; expected >= 1", file=sys.stderr)
            return 2
    try:
        summary = train(TrainConfig(**fields), Path(args.out))
    except MemVLNError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(
        json.dumps(
            {
                k: summary[k]
                for k in ("digest", "samples", "steps", "seconds", "final_loss", "best_val", "host")
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
