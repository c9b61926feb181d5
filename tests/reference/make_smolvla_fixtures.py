#!/usr/bin/env python3
"""Reference fixtures from LeRobot's own PyTorch SmolVLA, for the SmolVLA parity test.

    python3.12 -m venv .venv-lerobot
    .venv-lerobot/bin/pip install "lerobot[smolvla]==0.6.1"
    .venv-lerobot/bin/python tests/reference/make_smolvla_fixtures.py
    .venv-lerobot/bin/python tests/reference/make_smolvla_fixtures.py --dims base --out DIR

(LeRobot 0.6.1 needs Python >= 3.12; its smolvla extra brings transformers and num2words,
which SmolVLM's processor needs. Everything runs on the CPU and offline: nothing is read
from the Hugging Face hub.)

It builds LeRobot's `SmolVLAPolicy` (smolvla_offline.py: a local SmolVLM config, processor
and small byte-level BPE tokenizer stand in for SmolVLM2-500M-Video-Instruct), fills every
weight from a seeded normal, builds LeRobot's own pre- and post-processors
(`make_smolvla_pre_post_processors`) with seeded dataset statistics, and saves all three
with LeRobot's own `save_pretrained` into tests/fixtures/lerobot/smolvla/: config.json,
model.safetensors, policy_{pre,post}processor.json with the normaliser statistics, the
tokenizer's tokenizer.json, and the SmolVLM config as vlm_config.json (the heads the
weights' shapes do not tell, which vla-serve reads there). The saved config.json and the preprocessor's tokenizer
step then name HuggingFaceTB/SmolVLM2-500M-Video-Instruct, as a real checkpoint's do.

It then runs LeRobot's whole inference path on a fixed raw observation (two RGB8 frames
of sizes other than the model's and not square, a state in robot units, a task) with
fixed noise: preprocessor, `predict_action_chunk(batch, noise=...)`, postprocessor. The
intermediates are taken from that very run (wrappers around the policy's own methods and a
forward hook on the vision tower), not recomputed. reference.safetensors (no batch axis,
float32 unless said; the prompt in its metadata, under "prompt"):

    noise [chunk, max_action_dim]             the flow's starting point, t = 1
    image.<cam> uint8 [H, W, 3]               the raw frames as given
    state_raw [state_dim]                     the raw state
    state [max_state_dim]                     normalised and zero-padded, as the model takes it
    token_ids int64 [n]                       the prompt's tokens ("\\n" appended), valid ones
    token_ids_padded int64 [max_length]       as the tokenizer step gives them (right padding)
    token_mask uint8 [max_length]             its attention mask (1: valid)
    pixels.<cam> [3, S, S]                    after resize-with-pad (left / top) and x * 2 - 1
    vision.<cam> [patches, vision_width]      the vision tower's last_hidden_state
    image_emb.<cam> [tokens, text_width]      after the connector and the sqrt(width) scale
    prefix_k.first / prefix_v.first           layer 0's post-RoPE K / V
    prefix_k.last / prefix_v.last             the last kept layer's,
                                              [kv_heads, valid prefix tokens, head_dim]: images,
                                              the valid language tokens, the state token last
    velocity_t1 [chunk, max_action_dim]       denoise_step at t = 1 from the noise
    actions_model [chunk, max_action_dim]     the 10 Euler steps' result, padded, normalised
    actions [chunk, action_dim]               predict_action_chunk + postprocessor: robot units

The committed fixture is small but has every structural feature: SigLIP 32 px / 4 px
patches, 32 wide; a 2 x 2 pixel shuffle (64 patches -> 16 tokens a camera); a Llama-style
text model 64 wide with 4 heads over 2 K/V heads of 16, of which 3 of 4 layers are kept;
an expert 48 wide (0.75) whose layers alternate self- and cross-attention; chunk 10,
state 5 and action 6 padded to 8; the prompt padded to 12 tokens. Cameras, in prefix
order: top (a 24 x 40 frame, downscaled, padded on top) and wrist (27 x 21, upscaled,
padded on the left).

It checks that the saved directory, loaded back by LeRobot's own loaders, gives the same
actions bit for bit. CPU torch is deterministic here: re-running reproduces the files bit
for bit (same torch version and CPU).

`--dims base` writes the same at smolvla_base's dimensions (three 512 px cameras, chunk
50, 32-dim padding) with seeded weights rounded to bfloat16 and saved in bfloat16 (the
reference runs in float32 on exactly those weights); about 0.9 GB, never committed.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import shutil
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import smolvla_offline as so  # noqa: E402  (sets the hub offline before transformers loads)

import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import save_file  # noqa: E402

from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "lerobot" / "smolvla"
# The variants the repository ships, and where.
SHIPPED = {"small": OUT, "small-self": OUT.with_name("smolvla-self")}
PROMPT = "pick up the cube"
WRITTEN = {
    "config.json",
    "model.safetensors",
    "reference.safetensors",
    "tokenizer.json",
    "vlm_config.json",
}
# The tokenizer's training text (SmolVLA appends "\n" to every task).
CORPUS = [
    "pick up the cube\n",
    "pick up the red cube and put it in the basket\n",
    "open the top drawer and place the bowl inside\n",
    "stack the blocks on the left\n",
    "push the button twice, then close the drawer 12 times\n",
]

VARIANTS = {
    # name: dims, cameras (short name, raw frame H x W), state dim, action dim, feature shape
    "small": dict(dims=so.SMALL, cameras=[("top", (24, 40)), ("wrist", (27, 21))], state_dim=5,
                  action_dim=6, feature=(3, 32, 32), seed=0),
    # The small one with every expert layer attending to prefix and suffix together
    # (LeRobot's `attention_mode: self_attn`): tests/fixtures/lerobot/smolvla-self.
    "small-self": dict(dims=dataclasses.replace(so.SMALL, attention_mode="self_attn"),
                       cameras=[("top", (24, 40)), ("wrist", (27, 21))], state_dim=5,
                       action_dim=6, feature=(3, 32, 32), seed=0),
    "base": dict(dims=so.BASE, cameras=[("camera1", (480, 640)), ("camera2", (256, 256)), ("camera3", (360, 270))],
                 state_dim=6, action_dim=6, feature=(3, 256, 256), seed=0),
}


def features(v):
    inputs = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, v["feature"]) for c, _ in v["cameras"]}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (v["state_dim"],))
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (v["action_dim"],))}
    return inputs, outputs


def dataset_stats(state_dim: int, action_dim: int, seed: int) -> dict[str, dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)

    def stats(n: int) -> dict[str, torch.Tensor]:
        mean = torch.randn(n, generator=g)
        std = torch.rand(n, generator=g) + 0.5
        return {"mean": mean, "std": std, "min": mean - 2 * std, "max": mean + 2 * std,
                "q01": mean - 1.5 * std, "q99": mean + 1.5 * std}

    return {"observation.state": stats(state_dim), "action": stats(action_dim)}


def frame(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A smooth-ish RGB8 frame in integers only: coarse blocks mixed with 2 x 2-averaged noise."""
    coarse = rng.integers(0, 256, (h // 6 + 1, w // 6 + 1, 3), dtype=np.int64)
    coarse = np.repeat(np.repeat(coarse, 6, axis=0), 6, axis=1)[:h, :w]
    fine = rng.integers(0, 256, (h + 1, w + 1, 3), dtype=np.int64)
    fine = (fine[:-1, :-1] + fine[1:, :-1] + fine[:-1, 1:] + fine[1:, 1:]) // 4
    return ((3 * coarse + fine) // 4).astype(np.uint8)


def check_layout(policy) -> None:
    """Two facts a port depends on, asserted on LeRobot's own modules: the vision tower's
    position ids for a full-size image are 0..N-1, and the connector's pixel shuffle puts
    patch (I s + b, J s + a) of output token (I, J) at channel block b s + a."""
    vision = policy.model.vlm_with_expert.get_vlm_model().vision_model
    connector = policy.model.vlm_with_expert.get_vlm_model().connector
    emb = vision.embeddings
    size = vision.config.image_size
    x = torch.randn(1, 3, size, size, generator=torch.Generator().manual_seed(9))
    n = (size // vision.config.patch_size) ** 2
    with torch.no_grad():
        mask = torch.ones(1, size // emb.patch_size, size // emb.patch_size, dtype=torch.bool)
        got = emb(x, patch_attention_mask=mask)
        patches = emb.patch_embedding(x).flatten(2).transpose(1, 2)
        assert torch.equal(got, patches + emb.position_embedding(torch.arange(n))[None]), "position ids are not 0..N-1"
        s = connector.scale_factor
        side = int(n**0.5)
        h = torch.randn(1, n, vision.config.hidden_size, generator=torch.Generator().manual_seed(10))
        grid = h.view(side, side, -1)
        shuffled = torch.stack([
            torch.cat([grid[i * s + b, j * s + a] for b in range(s) for a in range(s)])
            for i in range(side // s) for j in range(side // s)
        ])
        assert torch.equal(connector.pixel_shuffle(h, s)[0], shuffled), "pixel shuffle layout"


class Capture:
    """Wraps the policy's own methods to keep what LeRobot's inference computes."""

    def __init__(self, policy):
        self.policy, self.model = policy, policy.model
        self.store: dict[str, object] = {"vision": [], "velocity": []}
        self.handles = []
        self._wrap(policy, "prepare_images", self._keep("images"))
        self._wrap(policy, "prepare_state", self._keep("state"))
        self._wrap(self.model, "embed_prefix", self._keep("prefix"))
        self._wrap(self.model, "sample_actions", self._keep("actions_model"))
        self._wrap(self.model.vlm_with_expert, "forward", self._prefill)
        self._wrap(self.model, "denoise_step", self._velocity)
        vision = self.model.vlm_with_expert.get_vlm_model().vision_model
        self.handles.append(vision.register_forward_hook(
            lambda _m, _i, out: self.store["vision"].append(out.last_hidden_state.clone())))

    def _wrap(self, obj, name, after):
        inner = getattr(obj, name)

        def wrapper(*args, **kwargs):
            out = inner(*args, **kwargs)
            after(out, args, kwargs)
            return out

        setattr(obj, name, wrapper)

    def _keep(self, key):
        def after(out, _args, _kwargs):
            assert key not in self.store, f"{key} computed twice"
            self.store[key] = out
        return after

    def _prefill(self, out, _args, kwargs):
        if kwargs.get("past_key_values") is None and kwargs["inputs_embeds"][1] is None:
            cache = out[1]
            self.store["kv"] = [(layer.keys.clone(), layer.values.clone()) for layer in cache.layers]

    def _velocity(self, out, _args, kwargs):
        self.store["velocity"].append((kwargs["timestep"].clone(), out.clone()))


def run(policy, pre, post, raw, noise):
    with torch.no_grad():
        batch = pre(dict(raw))
        return batch, post(policy.predict_action_chunk(batch, noise=noise.clone()))


def make(variant: str, out_dir: pathlib.Path) -> None:
    v = VARIANTS[variant]
    dims = v["dims"]
    started = time.time()
    torch.manual_seed(0)
    inputs, outputs = features(v)
    stats = dataset_stats(v["state_dim"], v["action_dim"], seed=4)
    with tempfile.TemporaryDirectory() as tmp:
        vlm_dir = so.write_vlm_dir(pathlib.Path(tmp) / "vlm", dims, CORPUS)
        round_to = torch.bfloat16 if variant == "base" else None
        policy = so.build_policy(dims, vlm_dir, inputs, outputs, seed=v["seed"], round_to=round_to,
                                 pad_language_to="max_length")
        cfg = policy.config
        pre, post = make_smolvla_pre_post_processors(cfg, stats)
        check_layout(policy)
        print(f"{variant}: built in {time.time() - started:.1f} s")

        # The raw observation, as a LeRobot robot gives it: CHW float frames in [0, 1].
        rng = np.random.default_rng(3)
        frames = {c: frame(rng, *hw) for c, hw in v["cameras"]}
        s = stats["observation.state"]
        state_raw = s["mean"] + s["std"] * torch.from_numpy(rng.standard_normal(v["state_dim"]).astype(np.float32))
        noise = torch.from_numpy(rng.standard_normal((1, dims.chunk_size, dims.max_action_dim)).astype(np.float32))
        raw = {f"observation.images.{c}": torch.from_numpy(f).permute(2, 0, 1).float() / 255 for c, f in frames.items()}
        raw["observation.state"] = state_raw
        raw["task"] = PROMPT

        cap = Capture(policy)
        t0 = time.time()
        batch, actions = run(policy, pre, post, raw, noise)
        print(f"{variant}: inference in {time.time() - t0:.1f} s")
        st = cap.store
        prefix_embs, prefix_pad, _ = st["prefix"]
        tokens = batch["observation.language.tokens"][0]
        tmask = batch["observation.language.attention_mask"][0]
        n_tokens = int(tmask.sum())
        assert bool(tmask[:n_tokens].all()), "right padding"
        assert len(st["vision"]) == len(frames) and len(st["velocity"]) == dims.num_steps
        t1, velocity = st["velocity"][0]
        assert float(t1[0]) == 1.0
        valid = prefix_pad[0]
        n_img = dims.image_size // dims.patch_size
        n_img = (n_img // dims.scale_factor) ** 2
        assert int(valid.sum()) == len(frames) * n_img + n_tokens + 1
        actions_model = st["actions_model"]
        expect = post(actions_model[:, :, : v["action_dim"]].clone())
        assert torch.equal(expect, actions), "postprocessed actions"

        reference: dict[str, torch.Tensor] = {"noise": noise[0]}
        for c, f in frames.items():
            reference[f"image.{c}"] = torch.from_numpy(f)
        reference["state_raw"] = state_raw
        reference["state"] = st["state"][0]
        reference["token_ids"] = tokens[:n_tokens].to(torch.int64)
        reference["token_ids_padded"] = tokens.to(torch.int64)
        reference["token_mask"] = tmask.to(torch.uint8)
        images, _ = st["images"]
        for i, c in enumerate(frames):
            reference[f"pixels.{c}"] = images[i][0]
            reference[f"vision.{c}"] = st["vision"][i][0]
            reference[f"image_emb.{c}"] = prefix_embs[0, i * n_img:(i + 1) * n_img]
        (k0, v0), (kl, vl) = st["kv"][0], st["kv"][-1]
        assert len(st["kv"]) == dims.num_vlm_layers
        reference["prefix_k.first"] = k0[0][:, valid]
        reference["prefix_v.first"] = v0[0][:, valid]
        reference["prefix_k.last"] = kl[0][:, valid]
        reference["prefix_v.last"] = vl[0][:, valid]
        reference["velocity_t1"] = velocity[0]
        reference["actions_model"] = actions_model[0]
        reference["actions"] = actions[0]
        reference = {k: t.detach().clone().contiguous() for k, t in reference.items()}

        # Save with LeRobot's own save_pretrained, then record the real VLM's name.
        out_dir.mkdir(parents=True, exist_ok=True)
        for f in out_dir.iterdir():  # what an earlier run wrote, nothing else
            if f.is_file() and (f.name in WRITTEN or f.name.startswith("policy_")):
                f.unlink()
        if round_to is not None:
            policy.to(round_to)
        policy.save_pretrained(out_dir)
        pre.save_pretrained(out_dir)
        post.save_pretrained(out_dir)
        shutil.copyfile(vlm_dir / "tokenizer.json", out_dir / "tokenizer.json")
        # The VLM's own config (its heads, which the weights' shapes do not tell): what a
        # user copies beside a SmolVLA built on a VLM the server does not know.
        shutil.copyfile(vlm_dir / "config.json", out_dir / "vlm_config.json")
        so.rewrite_vlm_name(out_dir)
        # One metadata entry only: safetensors writes several in a random order.
        save_file(reference, str(out_dir / "reference.safetensors"), metadata={"prompt": PROMPT})
        del policy, cap

        # The saved directory through LeRobot's own loaders gives the same actions.
        policy2, pre2, post2 = so.load_saved(out_dir, vlm_dir)
        _, actions2 = run(policy2, pre2, post2, raw, noise)
        assert torch.equal(actions2, actions), "the saved directory reloads to other actions"

    names = sorted(p.name for p in out_dir.iterdir())
    size = sum(p.stat().st_size for p in out_dir.iterdir())
    print(f"{variant}: {', '.join(names)} ({size / 1e6:.2f} MB) in {time.time() - started:.1f} s")
    print("  " + ", ".join(f"{k} {tuple(t.shape)}" for k, t in reference.items()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dims", choices=sorted(VARIANTS), default="small")
    parser.add_argument("--out", type=pathlib.Path, default=None,
                        help="output directory (default: tests/fixtures/lerobot/smolvla for --dims small, "
                             "smolvla-self for small-self)")
    args = parser.parse_args()
    if args.out is None:
        if args.dims not in SHIPPED:
            parser.error(f"--dims {args.dims} needs --out (about 0.9 GB; not for the repository)")
        args.out = SHIPPED[args.dims]
    make(args.dims, args.out)


if __name__ == "__main__":
    main()
