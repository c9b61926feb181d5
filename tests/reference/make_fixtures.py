#!/usr/bin/env python3
"""Reference fixtures from LeRobot's own PyTorch pi0 and pi0.5, at tiny dimensions, for
the parity tests (tests/lerobot_parity.rs).

    python3.12 -m venv .venv-lerobot
    .venv-lerobot/bin/pip install "lerobot[pi]==0.6.1"
    .venv-lerobot/bin/python tests/reference/make_fixtures.py

(LeRobot 0.6.1 needs Python >= 3.12. PyPI's torch wheel is the CUDA build; it runs on the
CPU here, which is where the fixtures are computed. PyTorch's CPU-only index would do
as well where it is reachable.)

For each variant it builds LeRobot's policy (`PI0Policy` / `PI05Policy`) shrunk to tiny
dimensions, fills every weight from a seeded normal, builds LeRobot's own pre- and
post-processors with seeded dataset statistics, and saves all three with LeRobot's own
`save_pretrained` into tests/fixtures/lerobot/<variant>/. That directory is exactly what
LeRobot writes: config.json, model.safetensors, policy_{pre,post}processor.json and the
normaliser statistics.

It then runs LeRobot's whole inference path on a fixed raw observation (two RGB8 images,
a state in robot units, a task) with fixed noise: preprocessor, `predict_action_chunk`,
postprocessor. reference.safetensors holds those inputs and the outputs: the normalised
state, the token ids, image embeddings, prefix K/V of the first and last layer (the
valid rows), the velocity at t = 1, the 10-step actions in model space, and the final
actions in robot units; and the image embeddings of two frames at other sizes (16 x 20,
50 x 36) after LeRobot's own resize-with-pad.

The PaliGemma tokenizer lives on the Hugging Face hub; the fixtures use a small BPE
tokenizer of their own (tests/fixtures/lerobot/tokenizer.json, built here) in its place,
and the saved preprocessor still names google/paligemma-3b-pt-224, as a real one does.

CPU torch is deterministic here: re-running reproduces the files bit for bit (same torch
version and CPU).
"""

from __future__ import annotations

import pathlib

import numpy as np
import torch
import transformers
from safetensors.torch import save_file
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors, trainers

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pi0 import modeling_pi0
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors
from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors

OUT = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"

# Tiny dimensions with the real models' head layout: SigLIP heads of 72 channels, Gemma
# with one K/V head (multi-query), as So400m, gemma_2b and gemma_300m have.
VISION = dict(hidden_size=144, num_hidden_layers=2, intermediate_size=64, num_attention_heads=2, patch_size=4, image_size=32)
VLM = dict(width=64, depth=2, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=32)
EXPERT = dict(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=32)
VOCAB = 320
HORIZON, N_ACTION_STEPS, MAX_DIM, MAX_TOKENS = 10, 5, 8, 48
STATE_DIM, ACTION_DIM = 6, 7
CAMERAS = ["observation.images.top", "observation.images.wrist"]
PROMPT = "pick up the cube"


def make_tokenizer() -> transformers.PreTrainedTokenizerFast:
    """A small SentencePiece-style BPE with Gemma's special ids (pad 0, eos 1, bos 2) and
    BOS added by its post-processor, as PaliGemma's tokenizer.json does."""
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.normalizer = normalizers.Replace(" ", "\u2581")
    tok.pre_tokenizer = pre_tokenizers.Metaspace()
    corpus = [
        "pick up the cube and put it in the basket\n",
        "open the top drawer and place the bowl inside\n",
        "Task: stack the blocks, State: 0 12 127 128 200 255;\nAction: ",
    ]
    trainer = trainers.BpeTrainer(vocab_size=300, special_tokens=["<pad>", "<eos>", "<bos>", "<unk>"])
    tok.train_from_iterator(corpus * 4, trainer)
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    tok.save(str(OUT / "tokenizer.json"))
    return transformers.PreTrainedTokenizerFast(
        tokenizer_file=str(OUT / "tokenizer.json"),
        bos_token="<bos>", eos_token="<eos>", pad_token="<pad>", unk_token="<unk>",
    )


def shrink() -> None:
    """LeRobot knows only the real Gemma sizes and hard-codes SigLIP So400m's and the
    vocabulary's; replace them with the tiny ones."""
    for module in (modeling_pi0, modeling_pi05):
        module.get_gemma_config = lambda v, m=module: {
            "gemma_2b": m.GemmaConfig(**VLM),
            "gemma_300m": m.GemmaConfig(**EXPERT),
        }[v]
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


def build(variant: str):
    features = dict(
        input_features={
            **{k: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)) for k in CAMERAS},
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    common = dict(dtype="float32", chunk_size=HORIZON, n_action_steps=N_ACTION_STEPS, max_state_dim=MAX_DIM,
                  max_action_dim=MAX_DIM, image_resolution=(32, 32), tokenizer_max_length=MAX_TOKENS, **features)
    if variant == "pi0":
        cfg = PI0Config(**common)
        policy = modeling_pi0.PI0Policy(cfg)
    else:
        cfg = PI05Config(**common)
        policy = modeling_pi05.PI05Policy(cfg)
    # The action expert's LM head is never used, but LeRobot builds and saves it with the
    # full 257152-row vocabulary (33 MB here); a small one keeps the fixture small.
    pwe = policy.model.paligemma_with_expert
    pwe.gemma_expert.lm_head = torch.nn.Linear(EXPERT["width"], VOCAB, bias=False)
    policy.eval()
    # Seeded weights of a scale that keeps every stage's output of order 1.
    g = torch.Generator().manual_seed(1 if variant == "pi0" else 2)
    with torch.no_grad():
        for _, p in policy.named_parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)
    return cfg, policy


def dataset_stats(seed: int) -> dict[str, dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)

    def stats(n: int) -> dict[str, torch.Tensor]:
        mean = torch.randn(n, generator=g)
        std = torch.rand(n, generator=g) + 0.5
        return {"mean": mean, "std": std, "min": mean - 2 * std, "max": mean + 2 * std,
                "q01": mean - 1.5 * std, "q99": mean + 1.5 * std}

    return {"observation.state": stats(STATE_DIM), "action": stats(ACTION_DIM)}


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
    cfg, policy = build(variant)
    makers = make_pi0_pre_post_processors if variant == "pi0" else make_pi05_pre_post_processors
    pre, post = makers(cfg, dataset_stats(4 if variant == "pi0" else 5))
    out_dir = OUT / variant
    out_dir.mkdir(parents=True, exist_ok=True)
    for f in out_dir.iterdir():
        f.unlink()
    policy.save_pretrained(out_dir)
    pre.save_pretrained(out_dir)
    post.save_pretrained(out_dir)

    rng = np.random.default_rng(3)
    rgb = [rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for _ in CAMERAS]
    stats = dataset_stats(4 if variant == "pi0" else 5)["observation.state"]
    state_raw = (stats["mean"] + stats["std"] * torch.from_numpy(rng.standard_normal(STATE_DIM).astype(np.float32)))
    noise = torch.from_numpy(rng.standard_normal((1, HORIZON, MAX_DIM)).astype(np.float32))
    # A raw observation as a LeRobot robot gives it: CHW float images in [0, 1].
    raw = {k: torch.from_numpy(i).permute(2, 0, 1).float() / 255 for k, i in zip(CAMERAS, rgb)}
    raw["observation.state"] = state_raw
    raw["task"] = PROMPT

    model = policy.model
    with torch.no_grad():
        batch = pre(raw)
        actions_robot = post(policy.predict_action_chunk(batch, noise=noise.clone()))
        images, masks = policy._preprocess_images(batch)  # noqa: SLF001
        tokens = batch["observation.language.tokens"]
        tmask = batch["observation.language.attention_mask"]
        embeddings = torch.cat([model.paligemma_with_expert.embed_image(i) for i in images], 1)
        pad, kv = prefix_cache(module, model, images, masks, tokens, tmask)
        if variant == "pi0":
            state = policy.prepare_state(batch)
            velocity = model.denoise_step(state, pad, kv, noise, torch.tensor([1.0]))
            actions = model.sample_actions(images, masks, tokens, tmask, state, noise=noise.clone(), num_steps=10)
        else:
            velocity = model.denoise_step(pad, kv, noise, torch.tensor([1.0]))
            actions = model.sample_actions(images, masks, tokens, tmask, noise=noise.clone(), num_steps=10)

    # Frames at other sizes (one upscaled, one downscaled), through LeRobot's own
    # resize-with-pad, to the image embeddings.
    odd = [rng.integers(0, 256, shape, dtype=np.uint8) for shape in ((16, 20, 3), (50, 36, 3))]
    raw_odd = dict(raw)
    raw_odd.update({k: torch.from_numpy(i).permute(2, 0, 1).float() / 255 for k, i in zip(CAMERAS, odd)})
    with torch.no_grad():
        images_odd, _ = policy._preprocess_images(pre(raw_odd))  # noqa: SLF001
        embeddings_odd = torch.cat([model.paligemma_with_expert.embed_image(i) for i in images_odd], 1)

    n_tokens = int(tmask.sum())
    valid = embeddings.shape[1] + n_tokens  # image tokens, then the unpadded prompt
    reference = {
        "image_0": torch.from_numpy(rgb[0]),
        "image_1": torch.from_numpy(rgb[1]),
        "state_raw": state_raw,
        "state_normalized": batch["observation.state"][0],
        "token_ids": tokens[0, :n_tokens].to(torch.int64),
        "noise": noise[0],
        "image_embeddings": embeddings[0],
        "prefix_k_first": kv.layers[0].keys[0, :, :valid],
        "prefix_v_first": kv.layers[0].values[0, :, :valid],
        "prefix_k_last": kv.layers[-1].keys[0, :, :valid],
        "prefix_v_last": kv.layers[-1].values[0, :, :valid],
        "velocity_t1": velocity[0],
        "actions_10": actions[0],
        "actions_robot": actions_robot[0],
        "image_odd_0": torch.from_numpy(odd[0]),
        "image_odd_1": torch.from_numpy(odd[1]),
        "image_embeddings_resized": embeddings_odd[0],
    }
    save_file({k: v.contiguous() for k, v in reference.items()}, out_dir / "reference.safetensors")
    names = sorted(p.name for p in out_dir.iterdir())
    print(f"{variant}: {', '.join(names)}")
    print("  " + ", ".join(f"{k} {tuple(v.shape)}" for k, v in reference.items()))


def main() -> None:
    torch.manual_seed(0)
    OUT.mkdir(parents=True, exist_ok=True)
    tokenizer = make_tokenizer()
    # LeRobot's TokenizerProcessorStep loads google/paligemma-3b-pt-224 from the hub.
    transformers.AutoTokenizer.from_pretrained = lambda name, *a, **k: tokenizer
    import lerobot.processor.tokenizer_processor as tp
    tp.AutoTokenizer.from_pretrained = transformers.AutoTokenizer.from_pretrained
    shrink()
    for variant in ("pi0", "pi05"):
        make(variant)


if __name__ == "__main__":
    main()
