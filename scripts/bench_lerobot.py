"""lerobot 0.6.1's PyTorch π0 (`PI0Policy`) or π0.5 (`PI05Policy`, for `type: pi05`) on a checkpoint robofft
exported (lerobot layout): strict load, parity of the sampled actions for the same noise, and the timings
`robofft bench checkpoint` reports for robofft.

Run by scripts/bench_lerobot.sh inside .venv-lerobot (Python 3.12), never by CI:
  bench_lerobot.py inputs  --checkpoint DIR --out IN.safetensors      # parity inputs (robofft `sample` format)
  bench_lerobot.py run     --checkpoint DIR --inputs IN --out OUT [--batch B --reps N --threads T]
  bench_lerobot.py compare --dir DIR                                  # robofft vs lerobot: parity + ratios

lerobot builds only the real π0 sizes: its variant table (gemma_2b / gemma_300m) and the SigLIP / vocabulary
sizes inside PaliGemmaWithExpertModel are fixed, and attention reshapes assume 8 heads. For robofft's smaller
architectures (robofft_architecture.json beside config.json) `patch_sizes` swaps those tables before the
model is built; the modules and the maths stay lerobot's.
"""

import argparse
import json
import os
import resource
import statistics
import sys
import time

import torch


def load_arch(ck):
    path = os.path.join(ck, "robofft_architecture.json")
    return json.load(open(path)) if os.path.exists(path) else None


def modeling(ck):
    """lerobot's modeling module for the checkpoint's policy type, and whether it is π0.5."""
    pi05 = json.load(open(os.path.join(ck, "config.json"))).get("type") == "pi05"
    if pi05:
        import lerobot.policies.pi05.modeling_pi05 as mp
    else:
        import lerobot.policies.pi0.modeling_pi0 as mp
    return mp, pi05


def patch_sizes(mp, arch):
    pg, ex, vis, vocab = arch["paligemma"], arch["action_expert"], arch["vision"], arch["vocab_size"]
    if pg["num_heads"] != 8 or ex["num_heads"] != 8:
        sys.exit("lerobot's π0 assumes 8 attention heads; this architecture has other counts")
    table = {
        "gemma_2b": mp.GemmaConfig(pg["width"], pg["depth"], pg["mlp_dim"], pg["num_heads"], pg["num_kv_heads"], pg["head_dim"]),
        "gemma_300m": mp.GemmaConfig(ex["width"], ex["depth"], ex["mlp_dim"], ex["num_heads"], ex["num_kv_heads"], ex["head_dim"]),
    }
    mp.get_gemma_config = lambda variant: table[variant]
    build_vlm, build_expert = mp.PaliGemmaForConditionalGenerationWithPiGemma, mp.PiGemmaForCausalLM

    def vlm(config):
        v = config.vision_config
        v.hidden_size, v.num_hidden_layers, v.intermediate_size = vis["width"], vis["depth"], vis["mlp_dim"]
        v.num_attention_heads, v.patch_size, v.layer_norm_eps = vis["num_heads"], vis["patch_size"], vis["layer_norm_eps"]
        v.projection_dim = pg["width"]
        config.text_config.vocab_size = vocab
        config._vocab_size = vocab
        config.image_token_index = vocab - 1  # unused: π0 feeds embeddings
        config.text_config.num_image_tokens = (v.image_size // v.patch_size) ** 2
        return build_vlm(config=config)

    def expert(config):
        config.vocab_size = vocab
        return build_expert(config=config)

    mp.PaliGemmaForConditionalGenerationWithPiGemma, mp.PiGemmaForCausalLM = vlm, expert


def build_policy(ck, train_expert_only=False):
    """PI0Policy / PI05Policy from robofft's config.json, weights loaded strictly from model.safetensors."""
    from safetensors import safe_open

    from lerobot.configs.policies import PreTrainedConfig

    mp, pi05 = modeling(ck)
    arch = load_arch(ck)
    if arch is not None:
        patch_sizes(mp, arch)
    cfg = PreTrainedConfig.from_pretrained(ck)  # lerobot's own parser: rejects unknown keys
    cfg.device, cfg.dtype, cfg.train_expert_only = "cpu", "float32", train_expert_only
    policy = mp.PI05Policy(cfg) if pi05 else mp.PI0Policy(cfg)
    # load_state_dict semantics (strict: every key once, no stranger), but streamed tensor by tensor through
    # lerobot's own key fix-ups: the real size would otherwise hold its 13 GB of f32 weights twice.
    target = policy.state_dict()
    seen, unexpected = set(), []
    with safe_open(os.path.join(ck, "model.safetensors"), framework="pt") as f:
        for key in f.keys():
            for k, v in policy._fix_pytorch_state_dict_keys({key: f.get_tensor(key)}, policy.config).items():
                if k not in target or target[k].shape != v.shape:
                    unexpected.append(f"{k} {tuple(v.shape)}")
                    continue
                with torch.no_grad():
                    target[k].copy_(v)
                seen.add(k)
    missing = [k for k in target if k not in seen]
    if missing or unexpected:
        sys.exit(f"robofft's weights do not load strictly: missing {missing}, unexpected {unexpected}")
    n = sum(t.numel() for t in target.values())
    print(f"lerobot {type(policy).__name__}: {len(target)} tensors, {n} parameters, loaded strictly", file=sys.stderr)
    return policy, cfg, arch, pi05


def sizes(cfg, arch):
    if arch is not None:
        return arch["vision"]["image_size"], arch["num_cameras"], arch["max_token_len"], arch["vocab_size"], arch["state_dim"], arch["action_horizon"], arch["action_dim"]
    s = cfg.image_resolution[0]
    return s, 3, cfg.tokenizer_max_length, 257152, cfg.max_state_dim, cfg.chunk_size, cfg.max_action_dim


def cmd_inputs(a):
    from safetensors.torch import save_file

    cfg = json.load(open(os.path.join(a.checkpoint, "config.json")))
    arch = load_arch(a.checkpoint)
    s = arch["vision"]["image_size"] if arch else cfg["image_resolution"][0]
    n = arch["num_cameras"] if arch else 3
    L, S, H, A = cfg["tokenizer_max_length"], cfg["max_state_dim"], cfg["chunk_size"], cfg["max_action_dim"]
    vocab = arch["vocab_size"] if arch else 257152
    g = torch.Generator().manual_seed(42)
    b = 2
    x = {
        "images": torch.tanh(torch.randn(b, n, 3, s, s, generator=g)),
        # LIBERO's layout in row 0 (third camera absent), only the base camera in row 1.
        "image_masks": torch.tensor([[1, 1, 0], [1, 0, 0]], dtype=torch.uint8)[:, :n],
        "tokens": torch.randint(3, vocab, (b, L), generator=g, dtype=torch.int64),
        "token_masks": torch.tensor([[1] * min(6, L) + [0] * (L - min(6, L)), [1] * min(12, L) + [0] * (L - min(12, L))], dtype=torch.uint8),
        "state": torch.randn(b, S, generator=g),
        "noise": torch.randn(b, H, A, generator=g),
        # One velocity evaluation at a noisy chunk and two times (robofft `sample` writes `velocity` for them).
        "x_t": torch.randn(b, H, A, generator=g),
        "time": torch.tensor([0.73, 0.21]),
    }
    save_file(x, a.out)


def lerobot_velocity(model, pi05, imgs, masks, tokens, tmask, state, x_t, time):
    """v(x_t, t) through lerobot's own prefix pass and `denoise_step`, as its `sample_actions` calls them."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

    embs, pad, att = model.embed_prefix(imgs, masks, tokens, tmask)
    mask4d = prepare_attention_masks_4d(make_att_2d_masks(pad, att))
    model.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = "eager"
    _, kv = model.paligemma_with_expert.forward(attention_mask=mask4d, position_ids=torch.cumsum(pad, dim=1) - 1, past_key_values=None, inputs_embeds=[embs, None], use_cache=True)
    if pi05:
        return model.denoise_step(prefix_pad_masks=pad, past_key_values=kv, x_t=x_t, timestep=time)
    return model.denoise_step(state=state, prefix_pad_masks=pad, past_key_values=kv, x_t=x_t, timestep=time)


def median_s(fn, reps):
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def cmd_run(a):
    from safetensors.torch import load_file, save_file

    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    policy, cfg, arch, pi05 = build_policy(a.checkpoint, train_expert_only=True)
    # π0.5 reads no continuous state (its state, when it has one, is prompt text): the calls take none.
    with_state = (lambda s: ()) if pi05 else (lambda s: (s,))
    model = policy.model
    model.eval()
    x = load_file(a.inputs)
    n = x["images"].shape[1]
    imgs = [x["images"][:, i].float() for i in range(n)]
    masks = [x["image_masks"][:, i] > 0 for i in range(n)]
    with torch.no_grad():
        actions = model.sample_actions(imgs, masks, x["tokens"].long(), x["token_masks"] > 0, *with_state(x["state"].float()), noise=x["noise"].float(), num_steps=10)
        velocity = lerobot_velocity(model, pi05, imgs, masks, x["tokens"].long(), x["token_masks"] > 0, x["state"].float(), x["x_t"].float(), x["time"].float())
    save_file({"actions": actions.contiguous(), "velocity": velocity.contiguous()}, a.out)

    # Timings at --batch on random inputs of the same shapes (LIBERO's camera layout: the third one absent).
    s, n, L, vocab, S, H, A = sizes(cfg, arch)
    b = a.batch
    g = torch.Generator().manual_seed(0)
    imgs = [torch.tanh(torch.randn(b, 3, s, s, generator=g)) for _ in range(n)]
    masks = [torch.full((b,), c + 1 < n or n == 1) for c in range(n)]
    tokens = torch.randint(0, vocab, (b, L), generator=g)
    tmask = torch.arange(L).expand(b, L) < max(1, L * 2 // 3)
    state = torch.randn(b, S, generator=g)
    noise = torch.randn(b, H, A, generator=g)
    with torch.no_grad():
        sample_s = median_s(lambda: model.sample_actions(imgs, masks, tokens, tmask, *with_state(state), noise=noise, num_steps=10), a.reps)
    model.train()
    acts = torch.randn(b, H, A, generator=g)
    t = torch.rand(b, generator=g)

    def step():
        model.zero_grad(set_to_none=True)
        model.forward(imgs, masks, tokens, tmask, *with_state(state), acts, noise, t).mean().backward()

    loss_s = median_s(step, a.reps)
    frozen = [k for k, p in model.named_parameters() if "paligemma_with_expert.paligemma." in k and p.grad is not None]
    if frozen:
        sys.exit(f"train_expert_only left gradients on the VLM: {frozen[:3]}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps({"impl": "lerobot", "batch": b, "threads": torch.get_num_threads(), "sample_ms": sample_s * 1e3, "loss_fwd_bwd_ms": loss_s * 1e3, "peak_rss_mib": peak}))


def cmd_compare(a):
    from safetensors.torch import load_file

    d = a.dir
    ours_all = load_file(os.path.join(d, "robofft_out.safetensors"))
    theirs_all = load_file(os.path.join(d, "lerobot_out.safetensors"))
    ours, theirs = ours_all["actions"], theirs_all["actions"]
    diff = (ours - theirs).abs().max().item()
    scale = theirs.abs().mean().item()
    dv = (ours_all["velocity"] - theirs_all["velocity"]).abs().max().item()
    r = json.load(open(os.path.join(d, "robofft.json")))
    l = json.load(open(os.path.join(d, "lerobot.json")))
    print(f"[{os.path.basename(d)}] same weights, same noise: 10-step actions max |robofft − lerobot| = {diff:.2e} (mean |a| {scale:.3f}), velocity at (x_t, t) {dv:.2e}")
    print(f"  batch {r['batch']}, {r['threads']} threads (lerobot {l['threads']}), f32 CPU, median")
    for key, what in [("sample_ms", "10-step chunk sampling"), ("loss_fwd_bwd_ms", "expert-only loss fwd+bwd"), ("peak_rss_mib", "peak RSS (MiB)")]:
        unit = "" if key.endswith("mib") else " ms"
        print(f"  {what:<28} robofft {r[key]:>10.1f}{unit}   lerobot {l[key]:>10.1f}{unit}   robofft/lerobot = {r[key] / l[key]:.2f}")
    if not (diff <= 1e-3 * max(1.0, scale) and dv <= 1e-3 * max(1.0, scale)):
        sys.exit(f"parity failed: actions {diff}, velocity {dv}")


def cmd_check(a):
    """A converted checkpoint as a lerobot user loads it: the policy strictly, both processor pipelines, and
    the preprocessor run on one raw observation; prints the normalised state and, for π0.5, the prompt
    lerobot builds from it (robofft's `tokenize --state` prints its own for comparison)."""
    import lerobot.processor.tokenizer_processor as tp
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.lerobot_types import TransitionKey
    from lerobot.processor.converters import create_transition
    from transformers import PreTrainedTokenizerFast

    # PaliGemma's tokenizer is gated on the hub: the checkpoint's own tokenizer.json stands in for it.
    tp.AutoTokenizer.from_pretrained = staticmethod(lambda name, **k: PreTrainedTokenizerFast(tokenizer_file=os.path.join(a.checkpoint, "tokenizer.json")))
    policy, cfg, arch, pi05 = build_policy(a.checkpoint)
    pre = PolicyProcessorPipeline.from_pretrained(a.checkpoint, config_filename="policy_preprocessor.json")
    post = PolicyProcessorPipeline.from_pretrained(a.checkpoint, config_filename="policy_postprocessor.json")
    state = torch.tensor([[float(x) for x in a.state.split(",")]])
    s = cfg.image_resolution[0]
    obs = {f"observation.images.{c}": torch.zeros(3, s, s) for c in ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]}
    obs["observation.state"] = state[0]
    t = create_transition(observation=obs, complementary_data={"task": a.task})
    prompt = None
    for step in pre.steps:
        if type(step).__name__ == "TokenizerProcessorStep":
            continue  # the prompt text is what is compared; the stand-in tokenizer's ids are not
        t = step(t)
        if type(step).__name__ == "Pi05PrepareStateTokenizerProcessorStep":
            prompt = t[TransitionKey.COMPLEMENTARY_DATA]["task"][0]
        if type(step).__name__ == "NormalizerProcessorStep":
            normalized = t[TransitionKey.OBSERVATION]["observation.state"]
    print(json.dumps({"policy": type(policy).__name__, "pre_steps": len(pre.steps), "post_steps": len(post.steps), "normalized_state": normalized.flatten().tolist(), "prompt": prompt}))


def main():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("check")
    k.add_argument("--checkpoint", required=True)
    k.add_argument("--state", required=True)
    k.add_argument("--task", default="pick up the black bowl")
    i = sub.add_parser("inputs")
    i.add_argument("--checkpoint", required=True)
    i.add_argument("--out", required=True)
    r = sub.add_parser("run")
    r.add_argument("--checkpoint", required=True)
    r.add_argument("--inputs", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--batch", type=int, default=1)
    r.add_argument("--reps", type=int, default=3)
    r.add_argument("--threads", type=int, default=2)
    c = sub.add_parser("compare")
    c.add_argument("--dir", required=True)
    a = p.parse_args()
    {"check": cmd_check, "inputs": cmd_inputs, "run": cmd_run, "compare": cmd_compare}[a.cmd](a)


if __name__ == "__main__":
    main()
