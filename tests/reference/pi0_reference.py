#!/usr/bin/env python3
"""Independent float64 re-derivation of the pi0 and pi0.5 forward passes, written from the published spec
(openpi models/pi0.py and gemma.py conventions as summarised in shared/docs/pi0.md and real_checkpoints.md),
not from robofft's Rust code. pi0.5 (architecture "pi05": true): no state token, action tokens are
action_in_proj(x_t) alone, and cond = swish(time_mlp_out(swish(time_mlp_in(posemb(t))))) modulates every
action-expert norm (adaRMSNorm: x_hat*(1+scale)+shift, residual x + gate*y).

Deliberately different choices from robofft, so that agreement means something:
  * one joint forward over prefix + suffix for every velocity (no KV cache), masked cameras kept;
  * patch embedding as an explicit per-patch contraction, K/V repeated to every query head;
  * everything in float64 with numpy only.

usage: pi0_reference.py CHECKPOINT_DIR INPUTS.safetensors OUT.safetensors [--steps K]
Inputs as `robofft sample` takes them (images, image_masks, tokens, token_masks, state, noise, x_t, time).
Writes `velocity` (at x_t, time) and `actions` (K-step Euler ODE from noise), both float64.
"""
import json
import struct
import sys

import numpy as np

MASK_VALUE = -2.3819763e38
DTYPES = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "U32": np.uint32, "U8": np.uint8,
          "I32": np.int32, "F16": np.float16}


def read_safetensors(path):
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    body = data[8 + n:]
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        s, e = info["data_offsets"]
        if info["dtype"] == "BF16":
            raw = np.frombuffer(body[s:e], dtype=np.uint16).astype(np.uint32) << 16
            arr = raw.view(np.float32)
        else:
            arr = np.frombuffer(body[s:e], dtype=DTYPES[info["dtype"]])
        out[name] = arr.reshape(info["shape"]).astype(np.float64)
    return out


def write_safetensors(path, tensors):
    header, blobs, off = {}, [], 0
    for name, arr in tensors.items():
        b = np.ascontiguousarray(arr, dtype=np.float64).tobytes()
        header[name] = {"dtype": "F64", "shape": list(arr.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def canonical(weights):
    """Any of the three layouts -> openpi-converted names, tied embedding resolved."""
    out = {}
    for k, v in weights.items():
        if k.startswith("model."):
            k = k[len("model."):]
        k = k.replace("paligemma.language_model.model.", "paligemma.model.language_model.")
        k = k.replace("paligemma.language_model.lm_head.", "paligemma.lm_head.")
        for mod in ("vision_tower.", "multi_modal_projector."):
            k = k.replace("paligemma." + mod, "paligemma.model." + mod)
        out[k] = v
    if "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight" not in out:
        out["paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"] = \
            out["paligemma_with_expert.paligemma.lm_head.weight"]
    return out


def gelu_tanh(x):
    return 0.5 * x * (1.0 + np.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * x ** 3)))


def layer_norm(x, w, b, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def rms_norm(x, w, eps):
    return x / np.sqrt((x * x).mean(-1, keepdims=True) + eps) * (1.0 + w)


def expert_norm(W, name, x, eps, cond):
    """Plain Gemma RMSNorm (gate None), or adaRMSNorm from `cond` when the weights have `<name>.dense`."""
    if cond is None:
        return rms_norm(x, W[name + ".weight"], eps), None
    mod = W[name + ".dense.weight"] @ cond + W[name + ".dense.bias"]
    scale, shift, gate = np.split(mod, 3)
    x_hat = x / np.sqrt((x * x).mean(-1, keepdims=True) + eps)
    return x_hat * (1.0 + scale) + shift, gate


def softmax(x):
    x = x - x.max(-1, keepdims=True)
    e = np.exp(x)
    return e / e.sum(-1, keepdims=True)


def siglip(W, cfg, img):
    """img [3,H,W] -> [patches, paligemma width]."""
    vt = "paligemma_with_expert.paligemma.model.vision_tower.vision_model."
    v = cfg["vision"]
    p = v["patch_size"]
    g = v["image_size"] // p
    kernel = W[vt + "embeddings.patch_embedding.weight"]
    tokens = []
    for i in range(g):
        for j in range(g):
            patch = img[:, i * p:(i + 1) * p, j * p:(j + 1) * p]
            tokens.append(np.tensordot(kernel, patch, axes=([1, 2, 3], [0, 1, 2])))
    x = np.stack(tokens) + W[vt + "embeddings.patch_embedding.bias"] + W[vt + "embeddings.position_embedding.weight"]
    heads, eps = v["num_heads"], v["layer_norm_eps"]
    hd = v["width"] // heads
    for layer in range(v["depth"]):
        pre = f"{vt}encoder.layers.{layer}."
        lin = lambda name, y: y @ W[pre + name + ".weight"].T + W[pre + name + ".bias"]
        h = layer_norm(x, W[pre + "layer_norm1.weight"], W[pre + "layer_norm1.bias"], eps)
        q, k, vv = (lin(f"self_attn.{n}_proj", h).reshape(-1, heads, hd) for n in "qkv")
        att = softmax(np.einsum("thd,shd->hts", q, k) / np.sqrt(hd))
        o = np.einsum("hts,shd->thd", att, vv).reshape(-1, heads * hd)
        x = x + lin("self_attn.out_proj", o)
        h = layer_norm(x, W[pre + "layer_norm2.weight"], W[pre + "layer_norm2.bias"], eps)
        x = x + lin("mlp.fc2", gelu_tanh(lin("mlp.fc1", h)))
    x = layer_norm(x, W[vt + "post_layernorm.weight"], W[vt + "post_layernorm.bias"], eps)
    proj = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear."
    return x @ W[proj + "weight"].T + W[proj + "bias"]


def posemb(t, dim):
    frac = np.linspace(0.0, 1.0, dim // 2)
    period = 4e-3 * (4.0 / 4e-3) ** frac
    arg = t * 2.0 * np.pi / period
    return np.concatenate([np.sin(arg), np.cos(arg)])


def rope(x, pos, theta):
    """x [T, heads, d], pos [T]; rotate-half."""
    d = x.shape[-1]
    inv = theta ** (-np.arange(0, d, 2) / d)
    ang = pos[:, None] * inv[None, :]
    cos, sin = np.cos(ang)[:, None, :], np.sin(ang)[:, None, :]
    x1, x2 = x[..., : d // 2], x[..., d // 2:]
    return np.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], -1)


def velocity(W, cfg, obs, b, x_t, t):
    pg, ex = cfg["paligemma"], cfg["action_expert"]
    lm = "paligemma_with_expert.paligemma.model.language_model."
    em = "paligemma_with_expert.gemma_expert.model."
    lin = lambda name, y: y @ W[name + ".weight"].T + W[name + ".bias"]
    # Prefix: every camera (masked ones included), then the scaled prompt.
    parts, pad = [], []
    n_tok = (cfg["vision"]["image_size"] // cfg["vision"]["patch_size"]) ** 2
    for c in range(cfg["num_cameras"]):
        parts.append(siglip(W, cfg, obs["images"][b, c]))
        pad += [obs["image_masks"][b, c] > 0.5] * n_tok
    ids = obs["tokens"][b].astype(np.int64)
    parts.append(W[lm + "embed_tokens.weight"][ids] * np.sqrt(pg["width"]))
    pad += list(obs["token_masks"][b] > 0.5)
    prefix = np.concatenate(parts)
    tp = len(pad)
    h = cfg["action_horizon"]
    swish = lambda y: y / (1.0 + np.exp(-y))
    a = lin("action_in_proj", x_t)
    if cfg.get("pi05", False):
        # Suffix: the action tokens alone; time becomes the adaRMSNorm condition.
        cond = swish(lin("time_mlp_out", swish(lin("time_mlp_in", posemb(t, ex["width"])))))
        suffix = a
        pad += [True] * h
        ar = [0] * tp + [1] + [0] * (h - 1)
    else:
        # Suffix: state token, then actions mixed with the time embedding.
        cond = None
        state_tok = lin("state_proj", obs["state"][b])[None]
        temb = np.broadcast_to(posemb(t, ex["width"]), (h, ex["width"]))
        mix = swish(lin("action_time_mlp_in", np.concatenate([a, temb], -1)))
        suffix = np.concatenate([state_tok, lin("action_time_mlp_out", mix)])
        pad += [True] * (1 + h)
        ar = [0] * tp + [1, 1] + [0] * (h - 1)
    conds = [None, cond]
    pad = np.array(pad)
    cum = np.cumsum(ar)
    n = len(pad)
    mask = np.array([[cum[j] <= cum[i] and pad[i] and pad[j] for j in range(n)] for i in range(n)])
    pos = (np.cumsum(pad) - 1).astype(np.float64)
    heads, kvh, hd = pg["num_heads"], pg["num_kv_heads"], pg["head_dim"]
    xs = [prefix, suffix]
    roots, cfgs = [lm, em], [pg, ex]
    for layer in range(pg["depth"]):
        qs, ks, vs, gates = [], [], [], []
        for e in range(2):
            pre = f"{roots[e]}layers.{layer}."
            hh, g = expert_norm(W, pre + "input_layernorm", xs[e], cfgs[e]["rms_norm_eps"], conds[e])
            gates.append(g)
            qs.append((hh @ W[pre + "self_attn.q_proj.weight"].T).reshape(-1, heads, hd))
            ks.append((hh @ W[pre + "self_attn.k_proj.weight"].T).reshape(-1, kvh, hd))
            vs.append((hh @ W[pre + "self_attn.v_proj.weight"].T).reshape(-1, kvh, hd))
        q = rope(np.concatenate(qs), pos, cfg["rope_theta"]) / np.sqrt(hd)
        k = rope(np.concatenate(ks), pos, cfg["rope_theta"])
        v = np.concatenate(vs)
        rep = heads // kvh
        k, v = np.repeat(k, rep, axis=1), np.repeat(v, rep, axis=1)
        logits = np.einsum("thd,shd->hts", q, k)
        att = softmax(np.where(mask[None], logits, MASK_VALUE))
        o = np.einsum("hts,shd->thd", att, v).reshape(n, heads * hd)
        outs = [o[:tp], o[tp:]]
        gated = lambda x, y, g: x + y if g is None else x + g * y
        for e in range(2):
            pre = f"{roots[e]}layers.{layer}."
            x = gated(xs[e], outs[e] @ W[pre + "self_attn.o_proj.weight"].T, gates[e])
            hh, g = expert_norm(W, pre + "post_attention_layernorm", x, cfgs[e]["rms_norm_eps"], conds[e])
            act = gelu_tanh(hh @ W[pre + "mlp.gate_proj.weight"].T)
            up = hh @ W[pre + "mlp.up_proj.weight"].T
            xs[e] = gated(x, (act * up) @ W[pre + "mlp.down_proj.weight"].T, g)
    out, _ = expert_norm(W, em + "norm", xs[1], ex["rms_norm_eps"], cond)
    return lin("action_out_proj", out[-h:])


def main():
    args = sys.argv[1:]
    steps = 10
    if "--steps" in args:
        i = args.index("--steps")
        steps = int(args[i + 1])
        del args[i:i + 2]
    ckpt, inputs, out_path = args
    import os

    arch = f"{ckpt}/robofft_architecture.json"
    if os.path.exists(arch):
        with open(arch) as f:
            cfg = json.load(f)
    else:  # robofft's older checkpoints kept the architecture inside config.json
        with open(f"{ckpt}/config.json") as f:
            cfg = json.load(f)["robofft_architecture"]
    W = canonical(read_safetensors(f"{ckpt}/model.safetensors"))
    obs = read_safetensors(inputs)
    B = obs["state"].shape[0]
    out = {}
    if "x_t" in obs:
        out["velocity"] = np.stack([velocity(W, cfg, obs, b, obs["x_t"][b], float(obs["time"][b])) for b in range(B)])
    actions = []
    for b in range(B):
        x = obs["noise"][b].copy()
        dt = -1.0 / steps
        t = 1.0
        while t >= -dt / 2:
            x = x + dt * velocity(W, cfg, obs, b, x, t)
            t += dt
        actions.append(x)
    out["actions"] = np.stack(actions)
    write_safetensors(out_path, out)


if __name__ == "__main__":
    main()
