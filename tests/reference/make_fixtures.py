#!/usr/bin/env python3
"""Reference fixtures from LeRobot's own PyTorch pi0 and pi0.5, at vla-serve's `tiny`
dimensions, for the parity tests (tests/lerobot_parity.rs).

    python3.12 -m venv .venv-lerobot
    .venv-lerobot/bin/pip install "lerobot[pi]==0.6.1"
    .venv-lerobot/bin/python tests/reference/make_fixtures.py

For each variant it builds LeRobot's model (`PI0Pytorch` / `PI05Pytorch`) shrunk to the
`tiny` preset, fills every weight from a seeded normal, and writes to
tests/fixtures/lerobot/<variant>/:
- model.safetensors: the weights under LeRobot's names (`model.` prefix, as its
  `save_pretrained` writes them; the unused `lm_head`s left out);
- config.json: the same dimensions in vla-serve's format;
- reference.safetensors: the inputs (two RGB8 images, token ids, state, noise) and
  LeRobot's outputs: image embeddings, prefix K/V of the first and last layer, the
  velocity at t = 1, and the 10-step actions.
CPU torch is deterministic here: re-running reproduces the files bit for bit (same
torch version and CPU).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import torch
from safetensors.torch import save_file

from lerobot.policies.pi0 import modeling_pi0
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config

OUT = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"

# The `tiny` preset (src/model/config.rs).
VISION = dict(hidden_size=32, num_hidden_layers=2, intermediate_size=64, num_attention_heads=2, patch_size=4, image_size=32)
VLM = dict(width=64, depth=2, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=32)
EXPERT = dict(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=32)
VOCAB = 320
HORIZON, ACTION_DIM, STATE_DIM, MAX_TOKENS = 10, 8, 8, 32
PROMPT = "pick up the cube"


def shrink(module) -> None:
    """LeRobot knows only the real Gemma sizes and hard-codes SigLIP So400m's and the
    vocabulary's; replace them with the tiny ones."""
    module.get_gemma_config = lambda v: {
        "gemma_2b": module.GemmaConfig(**VLM),
        "gemma_300m": module.GemmaConfig(**EXPERT),
    }[v]


def shrink_paligemma() -> None:
    cls = modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma
    inner = cls.__init__

    def init(self, config):
        for k, v in VISION.items():
            setattr(config.vision_config, k, v)
        config.vision_config.projection_dim = VLM["width"]
        config.text_config.vocab_size = VOCAB
        config._vocab_size = VOCAB  # noqa: SLF001
        config.image_token_index = VOCAB
        inner(self, config)

    cls.__init__ = init


def vla_config(variant: str) -> dict:
    gemma = lambda d, vocab: {**d, "vocab_size": vocab, "rms_norm_eps": 1e-6, "rope_theta": 10000.0}  # noqa: E731
    return {
        "name": f"lerobot-{variant}-tiny",
        "variant": variant,
        "vision": {"image_size": 32, "patch_size": 4, "width": 32, "depth": 2, "mlp_dim": 64, "num_heads": 2, "layer_norm_eps": 1e-6},
        "vlm": gemma(VLM, VOCAB),
        "expert": gemma(EXPERT, 0),
        "action_horizon": HORIZON,
        "action_dim": ACTION_DIM,
        "state_dim": STATE_DIM,
        "max_prompt_tokens": MAX_TOKENS,
        "cameras": ["base_0_rgb", "left_wrist_0_rgb"],
    }


def build(variant: str):
    common = dict(dtype="float32", chunk_size=HORIZON, n_action_steps=HORIZON, max_state_dim=STATE_DIM,
                  max_action_dim=ACTION_DIM, image_resolution=(32, 32), tokenizer_max_length=MAX_TOKENS)
    if variant == "pi0":
        model = modeling_pi0.PI0Pytorch(PI0Config(**common))
    else:
        model = modeling_pi05.PI05Pytorch(PI05Config(**common))
    model.eval()
    # Seeded weights of a scale that keeps every stage's output of order 1.
    g = torch.Generator().manual_seed(1 if variant == "pi0" else 2)
    with torch.no_grad():
        for _, p in model.named_parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)
    return model


def prefix_cache(module, model, images, masks, tokens, tmask):
    prefix_embs, pad, att = model.embed_prefix(images, masks, tokens, tmask)
    att2 = module.make_att_2d_masks(pad, att)
    pos = torch.cumsum(pad, dim=1) - 1
    _, kv = model.paligemma_with_expert.forward(
        attention_mask=module.prepare_attention_masks_4d(att2), position_ids=pos,
        past_key_values=None, inputs_embeds=[prefix_embs, None], use_cache=True,
    )
    return pad, kv


def make(variant: str) -> None:
    module = modeling_pi0 if variant == "pi0" else modeling_pi05
    model = build(variant)
    out_dir = OUT / variant
    out_dir.mkdir(parents=True, exist_ok=True)
    weights = {f"model.{k}": v.contiguous() for k, v in model.state_dict().items() if "lm_head" not in k}
    save_file(weights, out_dir / "model.safetensors")
    (out_dir / "config.json").write_text(json.dumps(vla_config(variant), indent=2) + "\n")

    rng = np.random.default_rng(3)
    rgb = [rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for _ in range(2)]
    # As vla-serve (and openpi) feed SigLIP: [0, 255] -> [-1, 1], NCHW.
    images = [torch.from_numpy(i).permute(2, 0, 1)[None].float() / 255 * 2 - 1 for i in rgb]
    masks = [torch.ones(1, dtype=torch.bool)] * 2
    state = torch.from_numpy(rng.standard_normal(STATE_DIM).astype(np.float32))[None]
    noise = torch.from_numpy(rng.standard_normal((1, HORIZON, ACTION_DIM)).astype(np.float32))
    # Byte-level ids (BOS 2, byte + 3) of a pi0-style prompt; the models take any ids.
    ids = [2] + [b + 3 for b in (PROMPT + "\n").encode()]
    tokens = torch.tensor([ids])
    tmask = torch.ones_like(tokens, dtype=torch.bool)

    with torch.no_grad():
        embeddings = torch.cat([model.paligemma_with_expert.embed_image(i) for i in images], 1)
        pad, kv = prefix_cache(module, model, images, masks, tokens, tmask)
        if variant == "pi0":
            velocity = model.denoise_step(state, pad, kv, noise, torch.tensor([1.0]))
            actions = model.sample_actions(images, masks, tokens, tmask, state, noise=noise.clone(), num_steps=10)
        else:
            velocity = model.denoise_step(pad, kv, noise, torch.tensor([1.0]))
            actions = model.sample_actions(images, masks, tokens, tmask, noise=noise.clone(), num_steps=10)

    reference = {
        "image_0": torch.from_numpy(rgb[0]),
        "image_1": torch.from_numpy(rgb[1]),
        "token_ids": torch.tensor(ids, dtype=torch.int64),
        "state": state[0],
        "noise": noise[0],
        "image_embeddings": embeddings[0],
        "prefix_k_first": kv.layers[0].keys[0],
        "prefix_v_first": kv.layers[0].values[0],
        "prefix_k_last": kv.layers[-1].keys[0],
        "prefix_v_last": kv.layers[-1].values[0],
        "velocity_t1": velocity[0],
        "actions_10": actions[0],
    }
    save_file({k: v.contiguous() for k, v in reference.items()}, out_dir / "reference.safetensors")
    print(f"{variant}: {len(weights)} tensors; " + ", ".join(f"{k} {tuple(v.shape)}" for k, v in reference.items()))


def main() -> None:
    torch.manual_seed(0)
    shrink(modeling_pi0)
    shrink(modeling_pi05)
    shrink_paligemma()
    for variant in ("pi0", "pi05"):
        make(variant)


if __name__ == "__main__":
    main()
