"""Fake-quant simulation of int8 recipes on a checkpoint at any depth, in minutes, not exports.

    python -m tools.sim_quant CKPT --config w7a8/w8a8 --config w8a7/w8a7 [--steps 2]
                              [--validation-frames 1,1,2] [--seed 0]

Each config is TEXT/VISION, each side one of:

    wWaA  symmetric per-output-channel W-bit weights, symmetric per-token (row) A-bit activations
          (the `token` recipe's arithmetic: w7a8 is its decoder, w8a8 its vision graph); W or
          A 0 leaves that operand float32
    ...+s the inputs of GELU-fed Linears (`linear_fc2`: the vision MLPs and mergers) shifted by
          GELU's lower bound and quantised unsigned per token (zero point 0, 0..2^A-1)
    ...+C bias correction: the weights' rounding error times the input's mean over the tokens
          of a calibration episode (other frames and instruction) added to the output
    ...+c the same with the mean of the call's own tokens (an oracle: the bound on +C)
    ...+g the weights rounded by GPTQ (Frantar et al., 2022) instead of to nearest: column by
          column along K, each column's rounding error spread over the columns not yet rounded
          through the inverse Hessian of the layer's inputs, H = X^T X over the calibration
          episode's tokens (damped by 1% of its mean diagonal). wWaA: the per-channel scales
          are round-to-nearest's; bW / bWz: each block's scale (and zero point) is taken from
          the block's weights as GPTQ reaches it, as GPTQ's grouped form does
    bW    W-bit weights and int8 activations in blocks of 32 along K (MatMulNBits,
          accuracy_level 4: the `blockwise` recipe); symmetric, 4 bits rounded as onnxruntime's
          MatMulNBits quantiser does (-8..7, the largest magnitude on -8)
    bWz   the same with a zero point per block (asymmetric: int4's default rtn-asym)
    fp    float32

A side may also be a comma list of SCOPE=SPEC items, the most specific scope winning: `attn`
(q/k/v/o projections), `mlp` (gate/up/down), `L<i>` (decoder layer i, or vision block i),
`L<i>.attn`, `L<i>.mlp`, and a bare SPEC for everything else. The int4 `mixed` form's decoder is
`w8a8,mlp=b4z`; with its first layer's MLP at 8 bits, `w8a8,mlp=b4z,L0.mlp=w8a8`.

Every nn.Linear of the decoder layers (TEXT) and of the vision tower, its mergers included
(VISION), computes with its weights and inputs rounded that way; the action rows of the head stay
float32 as in a bundle. The episode is the export's validation episode (memvln_export.validate:
same seed, smooth random scenes, the checkpoint's pyramid or --validation-frames), the model
transformers' own with its layers streamed from disk (memvln_export.streamref), so the full 2B
fits. Per config it prints the SQNR (dB) of the ten action logits and of the last position's
final-norm hidden state against float32, the prefill case, over the steps; then one JSON line.

What it leaves out: SmoothQuant's scales (the token recipe folds them in first; on checkpoints
without outlier channels they move little), onnxruntime's own rounding and op order. So it ranks
recipes; an export's parity report is the measurement.
"""

from __future__ import annotations

import argparse
import json
import random
import re
import sys
import time

import numpy as np

SIDE = re.compile(r"^(?:w(\d)a(\d)|b(\d)(z?)|fp)(\+[scCg]+)?$")
SCOPE = re.compile(r"^(?:(attn|mlp)|L(\d+)(?:\.(attn|mlp))?)$")


GELU_MIN = 0.1701  # min of x * Phi(x) (and of its tanh approximation), at x ~ -0.75


def parse_spec(text: str) -> tuple | None:
    m = SIDE.match(text)
    if not m:
        raise ValueError(f"{text!r}; expected wWaA, bW, bWz or fp")
    flags = m.group(5) or ""
    if text.startswith("fp") and flags:
        raise ValueError(f"{text!r}: fp takes no modifiers")
    shift = "s" in flags
    correct = "oracle" if "c" in flags else "calibrated" if "C" in flags else None
    if text.startswith("fp"):
        return None
    if m.group(3):
        kind = "zblock" if m.group(4) else "block"
        if "g" in flags:
            kind = "gptq_" + kind
        if not 2 <= int(m.group(3)) <= 8:
            raise ValueError(f"{text!r}: bits must be 2..8")
        return (kind, int(m.group(3)), 8, shift, correct)
    w, a = int(m.group(1)), int(m.group(2))
    if not (w == 0 or 2 <= w <= 8) or not (a == 0 or 2 <= a <= 8):
        raise ValueError(f"{text!r}: bits must be 2..8 (0: that operand stays float32)")
    if "g" in flags and not w:
        raise ValueError(f"{text!r}: +g rounds weights; expected W of 2..8")
    return ("gptq" if "g" in flags else "channel", w, a, shift, correct)


def parse_side(text: str):
    """One SPEC (a tuple, or None for float32), or {scope: spec} for a scoped list, where the
    scope is (layer or None, "attn" | "mlp" | None) and (None, None) is the bare default."""
    if "," not in text and "=" not in text:
        return parse_spec(text)
    scoped: dict[tuple, tuple | None] = {}
    for item in text.split(","):
        scope_text, _, spec = item.rpartition("=")
        if not scope_text:
            key = (None, None)
        else:
            m = SCOPE.match(scope_text)
            if not m:
                raise ValueError(f"{scope_text!r}; expected attn, mlp, L<i>, L<i>.attn or L<i>.mlp")
            key = (None, m.group(1)) if m.group(1) else (int(m.group(2)), m.group(3))
        if key in scoped:
            raise ValueError(f"{item!r}: that scope is given twice")
        scoped[key] = parse_spec(spec)
    scoped.setdefault((None, None), None)
    return scoped


def side_for(side, layer: int | None, group: str | None):
    """The spec one Linear computes with: the most specific scope of `side` that names it."""
    if not isinstance(side, dict):
        return side
    for key in ((layer, group), (layer, None), (None, group), (None, None)):
        if key in side:
            return side[key]
    return None


GROUPS = {"q_proj": "attn", "k_proj": "attn", "v_proj": "attn", "o_proj": "attn", "qkv": "attn",
          "proj": "attn", "gate_proj": "mlp", "up_proj": "mlp", "down_proj": "mlp",
          "linear_fc1": "mlp", "linear_fc2": "mlp"}  # fmt: skip
LAYER = re.compile(r"\.(?:layers|blocks)\.(\d+)\.")


def parse_config(text: str):
    parts = text.split("/")
    if len(parts) != 2:
        raise ValueError(f"{text!r}; expected TEXT/VISION, e.g. w7a8/w8a8")
    return parse_side(parts[0]), parse_side(parts[1])


def block_weights(w, bits: int, zero_point: bool):
    """`w` rounded in blocks of 32 along K. Symmetric: +-(2^(b-1)-1), except 4 bits, which
    onnxruntime's MatMulNBits quantiser rounds on -8..7 with the block's largest magnitude at -8.
    With a zero point: 0..2^b-1 spanning the block's min..max (the zero point rounded)."""
    import torch

    wb = w.reshape(w.shape[0], w.shape[1] // 32, 32)
    scale, zp, lo, hi = block_grid(wb, bits, zero_point)
    return ((torch.clamp(torch.round(wb / scale) + zp, lo, hi) - zp) * scale).reshape(w.shape)


def gptq_weights(w, hessian, bits: int, damp: float = 0.01, block: int = 128, group=None):
    """`w` [N, K] rounded by GPTQ's column order (no reordering) against inputs with Gram
    matrix `hessian` [K, K]: symmetric per-output-channel `bits`-bit values, or with `group`
    ("sym" or "zp") in blocks of 32 along K rounded as block_weights rounds them, each block's
    grid set from its weights when GPTQ reaches it. The Gram matrix is of the float inputs
    (the recipes' activation rounding is not in it). Returns the dequantised weights."""
    import torch

    weight = w.detach().to(torch.float64).clone()
    h = hessian.to(torch.float64).clone()
    k = h.shape[0]
    if group is not None and k % 32:
        raise ValueError(f"grouped GPTQ needs K a multiple of 32, got {k}")
    qmax = 2 ** (bits - 1) - 1
    scale = (weight.abs().amax(1).clamp_min(1e-30) / qmax).unsqueeze(1)  # [N, 1]: RTN's
    dead = torch.diag(h) == 0
    h[dead, dead] = 1.0
    weight[:, dead] = 0.0
    h += damp * torch.diag(h).mean() * torch.eye(k, dtype=h.dtype)
    hinv = torch.linalg.cholesky(torch.cholesky_inverse(torch.linalg.cholesky(h)), upper=True)
    out = torch.zeros_like(weight)
    for i1 in range(0, k, block):
        i2 = min(i1 + block, k)
        w1 = weight[:, i1:i2].clone()
        err1 = torch.zeros_like(w1)
        h1 = hinv[i1:i2, i1:i2]
        for i in range(i2 - i1):
            col = w1[:, i : i + 1]
            if group is not None and (i1 + i) % 32 == 0:  # the block's grid, from its weights now
                gs, gz, lo, hi = block_grid(w1[:, i : i + 32], bits, group == "zp")
            if group is not None:
                q = (torch.clamp(torch.round(col / gs) + gz, lo, hi) - gz) * gs
            else:
                q = torch.clamp(torch.round(col / scale), -qmax, qmax) * scale
            out[:, i1 + i : i1 + i + 1] = q
            e = (col - q) / h1[i, i]
            w1[:, i:] -= e @ h1[i : i + 1, i:]
            err1[:, i : i + 1] = e
        weight[:, i2:] -= err1 @ hinv[i1:i2, i2:]
    return out.to(w.dtype)


def block_grid(wb, bits: int, zero_point: bool):
    """The grid of blocks [..., 32] (block_weights' rules, above): (scale [..., 1], zero point
    [..., 1], lowest and highest integer); dequantised = (q - zero point) * scale."""
    import torch

    if zero_point:
        top = 2**bits - 1
        lo, hi = wb.amin(-1, keepdim=True).clamp_max(0), wb.amax(-1, keepdim=True).clamp_min(0)
        scale = ((hi - lo) / top).clamp_min(1e-30)
        return scale, torch.clamp(torch.round(-lo / scale), 0, top), 0, top
    zero = torch.zeros_like(wb[..., :1])
    if bits == 4:
        peak = torch.gather(wb, -1, wb.abs().argmax(-1, keepdim=True))
        return torch.where(peak == 0, torch.ones_like(peak), peak / -8), zero, -8, 7
    qw = 2 ** (bits - 1) - 1
    return wb.abs().amax(-1, keepdim=True).clamp_min(1e-30) / qw, zero, -qw, qw


def hessian_key(name: str) -> str:
    """Linears that read the same input share one Gram matrix (q/k/v, gate/up)."""
    head, _, last = name.rpartition(".")
    shared = {"q_proj": "qkv", "k_proj": "qkv", "v_proj": "qkv", "gate_proj": "gu", "up_proj": "gu"}
    return f"{head}.{shared.get(last, last)}"


def sqnr(ref: np.ndarray, x: np.ndarray) -> float:
    ref, x = ref.astype(np.float64), x.astype(np.float64)
    noise = ((ref - x) ** 2).sum()
    return float("inf") if noise == 0 else float(10 * np.log10((ref**2).sum() / noise))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--config", action="append", required=True, help="TEXT/VISION")
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--validation-frames", default=None, help="e.g. 1,1,2")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--calibration-steps", type=int, default=2, help="for +C and +g")
    args = parser.parse_args(argv)
    try:
        configs = {c: parse_config(c) for c in args.config}
    except ValueError as exc:
        print(f"sim_quant: --config {exc}", file=sys.stderr)
        return 2
    if args.steps < 1:
        print(f"sim_quant: --steps {args.steps}; expected at least 1", file=sys.stderr)
        return 2

    import dataclasses

    import torch

    from memvln_edge.checkpoint import load_checkpoint
    from memvln_edge.errors import MemVLNError
    from memvln_export.streamref import streamed_hf_model
    from memvln_export.validate import INSTRUCTION_WORDS, Episode

    torch.set_num_threads(args.threads)
    try:
        ckpt = load_checkpoint(args.ckpt)
        pyramid = ckpt.spec.pyramid
        if args.validation_frames:
            counts = tuple(int(x) for x in args.validation_frames.split(","))
            pyramid = dataclasses.replace(pyramid, counts=counts).validate("--validation-frames")
    except (MemVLNError, ValueError) as exc:
        print(f"sim_quant: {exc}", file=sys.stderr)
        return 2

    model = streamed_hf_model(ckpt)
    for name, module in model.named_modules():
        if isinstance(module, torch.nn.Linear):
            module._sim_side = "vision" if ".visual." in f".{name}" else "text"
            module._sim_gelu_fed = name.endswith("linear_fc2")
            module._sim_name = name
            m = LAYER.search(f".{name}")
            module._sim_layer = int(m.group(1)) if m else None
            module._sim_group = GROUPS.get(name.rsplit(".", 1)[-1]) if m else None
    active: dict[str, tuple | None] = {"text": None, "vision": None}
    linear_forward = torch.nn.Linear.forward
    means: dict[str, tuple] = {}  # module -> (sum of inputs over tokens, tokens): calibration
    grams: dict[str, torch.Tensor] = {}  # hessian_key -> X^T X over the calibration tokens (+g)
    gptq_cache: dict[tuple, torch.Tensor] = {}  # (module, bits) -> its GPTQ-rounded weights
    recording = {"on": False, "grams": False}

    def fake_forward(self, x):
        side = side_for(
            active.get(getattr(self, "_sim_side", "")),
            getattr(self, "_sim_layer", None),
            getattr(self, "_sim_group", None),
        )
        if recording["on"] and hasattr(self, "_sim_name"):
            flat = x.detach().reshape(-1, x.shape[-1]).double()
            total, count = means.get(self._sim_name, (0.0, 0))
            means[self._sim_name] = (total + flat.sum(0), count + flat.shape[0])
            key = hessian_key(self._sim_name)
            if recording["grams"] and (key, x.data_ptr()) not in recording["seen"]:
                recording["seen"].add((key, x.data_ptr()))  # an input the Linears share: once
                g = flat.float()
                grams[key] = grams[key] + g.T @ g if key in grams else g.T @ g
        if side is None:
            return linear_forward(self, x)
        kind, wbits, abits, shift, correct = side
        w = self.weight
        if kind in ("channel", "gptq"):
            wq = w
            if kind == "gptq":
                cached = (self._sim_name, wbits)
                if cached not in gptq_cache:
                    gptq_cache[cached] = gptq_weights(w, grams[hessian_key(self._sim_name)], wbits)
                wq = gptq_cache[cached]
            elif wbits:
                qw = 2 ** (wbits - 1) - 1
                sw = w.abs().amax(1, keepdim=True).clamp_min(1e-30) / qw
                wq = torch.clamp(torch.round(w / sw), -qw, qw) * sw
            xq = x
            if abits and shift and getattr(self, "_sim_gelu_fed", False):
                qa = 2**abits - 1
                xs = x + GELU_MIN
                sa = xs.amax(-1, keepdim=True).clamp_min(1e-30) / qa
                xq = torch.clamp(torch.round(xs / sa), 0, qa) * sa - GELU_MIN
            elif abits:
                qa = 2 ** (abits - 1) - 1
                sa = x.abs().amax(-1, keepdim=True).clamp_min(1e-30) / qa
                xq = torch.clamp(torch.round(x / sa), -qa, qa) * sa
        else:  # blocks of 32 along K, weights and activations alike
            k = w.shape[1]
            if k % 32:
                return linear_forward(self, x)
            if kind.startswith("gptq_"):
                cached = (self._sim_name, wbits, kind)
                if cached not in gptq_cache:
                    group = "zp" if kind == "gptq_zblock" else "sym"
                    h = grams[hessian_key(self._sim_name)]
                    gptq_cache[cached] = gptq_weights(w, h, wbits, group=group)
                wq = gptq_cache[cached]
            else:
                wq = block_weights(w, wbits, kind == "zblock")
            xb = x.reshape(*x.shape[:-1], k // 32, 32)
            sa = xb.abs().amax(-1, keepdim=True).clamp_min(1e-30) / 127
            xq = (torch.clamp(torch.round(xb / sa), -127, 127) * sa).reshape(x.shape)
        y = torch.nn.functional.linear(xq, wq, self.bias)
        if correct:  # the weights' error on the inputs' mean over tokens, added back
            if correct == "oracle":
                mean = x.reshape(-1, x.shape[-1]).mean(0)
            else:
                total, count = means[self._sim_name]
                mean = total / count
            y = y + (w - wq) @ mean
        return y

    torch.nn.Linear.forward = fake_forward
    words = random.Random(args.seed).choices(INSTRUCTION_WORDS, k=8)
    ep = Episode(ckpt, model, args.seed, None, pyramid)
    ep.policy.reset(" ".join(words) + ".")
    action_ids = ep.action_ids

    def run(inputs, config):
        active["text"], active["vision"] = config
        with torch.inference_mode():
            vision = model.model.get_image_features(
                inputs["pixel_values"], inputs["image_grid_thw"], return_dict=True
            )
            active["vision"] = None  # the vision side is done; the decoder's side only now
            out = model.model(
                input_ids=inputs["input_ids"],
                position_ids=inputs["position_ids"],
                image_grid_thw=inputs["image_grid_thw"],
                mm_encoder_outputs={"image": vision},
            )
            last = out.last_hidden_state[0, -1]
            active["text"] = None
            logits = model.lm_head(last)
        emb = np.concatenate([v.reshape(-1).numpy() for v in vision.pooler_output])
        return last.numpy().copy(), logits.numpy()[action_ids].copy(), emb

    def specs(side):
        return side.values() if isinstance(side, dict) else [side]

    wants_grams = any(
        spec and spec[0].startswith("gptq")
        for config in configs.values()
        for side in config
        for spec in specs(side)
    )
    if wants_grams or any(
        spec and spec[4] == "calibrated"
        for config in configs.values()
        for side in config
        for spec in specs(side)
    ):
        # the calibration episode: other frames and instruction, as memvln_export.smooth's
        from memvln_export.smooth import CALIBRATION_SEED_OFFSET

        seed = args.seed + CALIBRATION_SEED_OFFSET
        cal = Episode(ckpt, model, seed, None, pyramid)
        cal.policy.reset(" ".join(random.Random(seed).choices(INSTRUCTION_WORDS, k=8)) + ".")
        recording["on"], recording["grams"] = True, wants_grams
        for _ in range(args.calibration_steps):
            recording["seen"] = set()
            run(cal.policy.build_inputs(cal.frame())[0], (None, None))
        recording["on"] = recording["grams"] = False
        means = {k: (v[0].float(), v[1]) for k, v in means.items()}

    sums = {c: {"logits": [], "hidden": [], "vision": [], "agree": 0} for c in configs}
    t0 = time.perf_counter()
    for step in range(args.steps):
        inputs, _seq = ep.policy.build_inputs(ep.frame())
        ref_last, ref_act, ref_emb = run(inputs, (None, None))
        for name, config in configs.items():
            last, act, emb = run(inputs, config)
            s = sums[name]
            s["logits"].append((ref_act, act))
            s["hidden"].append((ref_last, last))
            s["vision"].append((ref_emb, emb))
            s["agree"] += int(np.argmax(act) == np.argmax(ref_act))
            print(
                f"step {step} {name}: action logits {sqnr(ref_act, act):.2f} dB, last hidden "
                f"{sqnr(ref_last, last):.2f} dB, image embeds {sqnr(ref_emb, emb):.2f} dB "
                f"({time.perf_counter() - t0:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
    result = {"ckpt": args.ckpt, "steps": args.steps, "counts": list(pyramid.counts), "configs": {}}
    for name, s in sums.items():
        row = {}
        for key in ("logits", "hidden", "vision"):
            ref = np.concatenate([a.ravel() for a, _ in s[key]])
            got = np.concatenate([b.ravel() for _, b in s[key]])
            row[key + "_db"] = round(sqnr(ref, got), 2)
        row["top1_agree"] = f"{s['agree']}/{args.steps}"
        result["configs"][name] = row
        print(
            f"{name}: action logits {row['logits_db']} dB, last hidden {row['hidden_db']} dB, "
            f"image embeds {row['vision_db']} dB, top-1 {row['top1_agree']}",
            file=sys.stderr,
        )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
