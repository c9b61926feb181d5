"""LeRobot's SmolVLA built without the Hugging Face hub.

`SmolVLMWithExpertModel` reads its VLM's config and processor with
`AutoConfig.from_pretrained(vlm_model_name)` / `AutoProcessor.from_pretrained(vlm_model_name)`,
and LeRobot's tokenizer step loads `AutoTokenizer.from_pretrained(vlm_model_name)`. Pointing
`vlm_model_name` at a local directory written by `write_vlm_dir` (a SmolVLM config, a
SmolVLM processor and a small byte-level BPE tokenizer standing in for SmolVLM2's) lets
`SmolVLAPolicy` and its processors build with no network at all, at any dimensions.

    dims = SMALL                      # or BASE: SmolVLM2-500M / smolvla_base's sizes
    vlm = write_vlm_dir(some_dir, dims, prompts)
    policy = build_policy(dims, vlm, input_features, output_features, seed=0)

Used by make_smolvla_fixtures.py (the parity fixtures and the full-size reference), and
meant for training and benchmark scripts that need a SmolVLA of their own.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib

# Nothing here may reach the hub; everything is local.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch  # noqa: E402
import transformers  # noqa: E402
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers  # noqa: E402
from torch import nn  # noqa: E402

# The name a real checkpoint records as its VLM (and as its tokenizer).
REAL_VLM_NAME = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"

# SmolVLM2's special tokens: the first three at ids 0, 1, 2 as in SmolVLM2 (unk, bos,
# pad), the image tokens and the end of utterance added after the trained vocabulary.
BASE_SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
EXTRA_SPECIAL = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}


@dataclasses.dataclass(frozen=True)
class Dims:
    # Vision tower (SigLIP, as SmolVLM's).
    image_size: int
    patch_size: int
    vision_width: int
    vision_layers: int
    vision_heads: int
    vision_mlp: int
    scale_factor: int
    # Text model (SmolLM2, Llama-style).
    text_width: int
    text_heads: int
    text_kv_heads: int
    head_dim: int
    text_mlp: int
    text_layers: int
    num_vlm_layers: int
    # Embedding rows: at least the tokenizer's size (None: exactly the tokenizer's size).
    vocab_size: int | None
    # SmolVLAConfig.
    chunk_size: int
    n_action_steps: int
    max_state_dim: int
    max_action_dim: int
    tokenizer_max_length: int
    resize: int
    num_steps: int = 10
    expert_width_multiplier: float = 0.75
    self_attn_every_n_layers: int = 2
    attention_mode: str = "cross_attn"
    rope_theta: float = 100000.0
    max_position_embeddings: int = 8192
    rms_norm_eps: float = 1e-5
    layer_norm_eps: float = 1e-6


# Small, with every structural feature: grouped-query attention, a truncated text model
# with an odd number of kept layers, self- and cross-attention expert layers, an expert
# head_dim that is not its width over its heads, a 2 x 2 pixel shuffle.
SMALL = Dims(
    image_size=32, patch_size=4, vision_width=32, vision_layers=2, vision_heads=2, vision_mlp=64,
    scale_factor=2,
    text_width=64, text_heads=4, text_kv_heads=2, head_dim=16, text_mlp=128, text_layers=4,
    num_vlm_layers=3, vocab_size=None,
    chunk_size=10, n_action_steps=5, max_state_dim=8, max_action_dim=8, tokenizer_max_length=12,
    resize=32,
)

# smolvla_base: SmolVLM2-500M-Video-Instruct (SigLIP base at 512 / 16, SmolLM2-360M's text
# model of which 16 of 32 layers are kept) and SmolVLAConfig's defaults.
BASE = Dims(
    image_size=512, patch_size=16, vision_width=768, vision_layers=12, vision_heads=12, vision_mlp=3072,
    scale_factor=4,
    text_width=960, text_heads=15, text_kv_heads=5, head_dim=64, text_mlp=2560, text_layers=32,
    num_vlm_layers=16, vocab_size=49280,
    chunk_size=50, n_action_steps=50, max_state_dim=32, max_action_dim=32, tokenizer_max_length=48,
    resize=512,
)


def make_tokenizer(prompts: list[str], vocab_size: int = 320) -> Tokenizer:
    """A small byte-level BPE shaped like SmolVLM2's GPT-2-style tokenizer: digits split one
    by one, then the byte-level pre-tokenizer; byte-level decoder; no post-processor (so
    nothing is added on encode); SmolVLM2's special tokens."""
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Digits(individual_digits=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True),
    ])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size, special_tokens=BASE_SPECIAL,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False,
    )
    tok.train_from_iterator(prompts * 4, trainer)
    tok.add_special_tokens(list(EXTRA_SPECIAL.values()))
    return tok


def _fast_tokenizer(tokenizer_file: pathlib.Path) -> transformers.PreTrainedTokenizerFast:
    return transformers.PreTrainedTokenizerFast(
        tokenizer_file=str(tokenizer_file),
        unk_token="<|endoftext|>", bos_token="<|im_start|>", eos_token="<end_of_utterance>",
        pad_token="<|im_end|>", extra_special_tokens=dict(EXTRA_SPECIAL),
        model_max_length=8192,
    )


def vlm_config(dims: Dims, vocab: int, image_token_id: int, pad_token_id: int) -> transformers.SmolVLMConfig:
    text = dict(
        model_type="llama", vocab_size=vocab, hidden_size=dims.text_width,
        intermediate_size=dims.text_mlp, num_hidden_layers=dims.text_layers,
        num_attention_heads=dims.text_heads, num_key_value_heads=dims.text_kv_heads,
        head_dim=dims.head_dim, hidden_act="silu", max_position_embeddings=dims.max_position_embeddings,
        rms_norm_eps=dims.rms_norm_eps, rope_parameters={"rope_type": "default", "rope_theta": dims.rope_theta},
        tie_word_embeddings=False, pad_token_id=pad_token_id, bos_token_id=1, eos_token_id=2,
        attention_bias=False, mlp_bias=False,
    )
    vision = dict(
        hidden_size=dims.vision_width, intermediate_size=dims.vision_mlp,
        num_hidden_layers=dims.vision_layers, num_attention_heads=dims.vision_heads,
        num_channels=3, image_size=dims.image_size, patch_size=dims.patch_size,
        hidden_act="gelu_pytorch_tanh", layer_norm_eps=dims.layer_norm_eps,
    )
    return transformers.SmolVLMConfig(
        vision_config=vision, text_config=text, scale_factor=dims.scale_factor,
        image_token_id=image_token_id, pad_token_id=pad_token_id, tie_word_embeddings=False,
    )


def write_vlm_dir(path: str | pathlib.Path, dims: Dims, prompts: list[str]) -> pathlib.Path:
    """Writes a SmolVLM config, processor and tokenizer (tokenizer.json trained on
    `prompts`) to `path`; the directory stands in for `vlm_model_name`. Deterministic."""
    path = pathlib.Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tok = make_tokenizer(prompts)
    tok.save(str(path / "tokenizer.json"))
    fast = _fast_tokenizer(path / "tokenizer.json")
    vocab = len(fast)
    if dims.vocab_size is not None:
        vocab = max(vocab, dims.vocab_size)
    config = vlm_config(dims, vocab, fast.convert_tokens_to_ids(EXTRA_SPECIAL["image_token"]), fast.pad_token_id)
    config.save_pretrained(path)
    # Only the tokenizer is used by SmolVLA; the image and video processors are what
    # SmolVLM's processor needs to exist (sized like SmolVLM2's: 512 px tiles).
    image_processor = transformers.SmolVLMImageProcessor(
        size={"longest_edge": 4 * dims.image_size}, max_image_size={"longest_edge": dims.image_size},
        image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5],
    )
    video_processor = transformers.SmolVLMVideoProcessor(
        size={"longest_edge": dims.image_size}, max_image_size={"longest_edge": dims.image_size},
        image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5],
    )
    image_seq_len = (dims.image_size // dims.patch_size) ** 2 // dims.scale_factor**2
    processor = transformers.SmolVLMProcessor(
        image_processor=image_processor, tokenizer=fast, video_processor=video_processor,
        image_seq_len=image_seq_len,
    )
    processor.save_pretrained(path)
    # save_pretrained rewrites tokenizer.json from the fast tokenizer; keep it as trained.
    tok.save(str(path / "tokenizer.json"))
    return path


def smolvla_config(dims: Dims, vlm_dir: str | pathlib.Path, input_features, output_features, **overrides):
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    fields = dict(
        vlm_model_name=str(vlm_dir), load_vlm_weights=False, num_vlm_layers=dims.num_vlm_layers,
        attention_mode=dims.attention_mode, self_attn_every_n_layers=dims.self_attn_every_n_layers,
        expert_width_multiplier=dims.expert_width_multiplier, chunk_size=dims.chunk_size,
        n_action_steps=dims.n_action_steps, max_state_dim=dims.max_state_dim,
        max_action_dim=dims.max_action_dim, resize_imgs_with_padding=(dims.resize, dims.resize),
        tokenizer_max_length=dims.tokenizer_max_length, num_steps=dims.num_steps,
        input_features=input_features, output_features=output_features, device="cpu",
    )
    fields.update(overrides)
    return SmolVLAConfig(**fields)


def seed_weights(model: nn.Module, seed: int) -> None:
    """Every parameter from a seeded normal, of a scale that keeps activations of order 1:
    matrices (linear, convolution, embedding) std 1 / sqrt(fan_in) (an embedding's rows
    std 1 / sqrt(width): SmolVLA scales them by sqrt(width)); biases std 0.1; LayerNorm /
    RMSNorm weights 1 + 0.1 N(0, 1). Parameters are visited in registration order."""
    owner = {}
    for mname, module in model.named_modules():
        for pname, _ in module.named_parameters(recurse=False):
            owner[f"{mname}.{pname}" if mname else pname] = module
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            module = owner[name]
            kind = type(module).__name__
            noise = torch.randn(p.shape, generator=g, dtype=torch.float32)
            leaf = name.rsplit(".", 1)[-1]
            if isinstance(module, nn.LayerNorm) or "RMSNorm" in kind:
                value = (1 + 0.1 * noise) if leaf == "weight" else 0.1 * noise
            elif leaf == "bias":
                value = 0.1 * noise
            elif isinstance(module, nn.Embedding):
                value = noise / math.sqrt(p.shape[1])
            elif isinstance(module, (nn.Linear, nn.Conv2d)):
                value = noise / math.sqrt(p[0].numel())
            else:
                raise TypeError(f"no initialisation rule for {name} ({kind})")
            p.copy_(value.to(p.dtype))


def build_policy(dims: Dims, vlm_dir, input_features, output_features, seed: int | None = 0,
                 round_to: torch.dtype | None = None, **overrides):
    """LeRobot's `SmolVLAPolicy` at `dims`, offline (`vlm_dir` from `write_vlm_dir`), in eval
    mode, float32. `seed` fills every weight with `seed_weights` (None: PyTorch's default
    initialisation, e.g. for training). `round_to` (e.g. torch.bfloat16) rounds every weight
    to that dtype's values while keeping float32, so a copy saved in that dtype holds
    exactly the weights the float32 reference ran with."""
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    config = smolvla_config(dims, vlm_dir, input_features, output_features, **overrides)
    policy = SmolVLAPolicy(config)
    if seed is not None:
        seed_weights(policy, seed)
    if round_to is not None:
        with torch.no_grad():
            for p in policy.parameters():
                p.copy_(p.to(round_to).to(torch.float32))
    return policy.eval()


def rewrite_vlm_name(directory: str | pathlib.Path, name: str = REAL_VLM_NAME) -> None:
    """After saving: the policy's config.json and its preprocessor's tokenizer step name the
    local VLM directory; record `name` instead, as a real checkpoint does."""
    directory = pathlib.Path(directory)
    config_file = directory / "config.json"
    config = json.loads(config_file.read_text())
    config["vlm_model_name"] = name
    config_file.write_text(json.dumps(config, indent=4) + "\n")
    pre_file = directory / "policy_preprocessor.json"
    if pre_file.exists():
        pre = json.loads(pre_file.read_text())
        for step in pre["steps"]:
            if "tokenizer_name" in step.get("config", {}):
                step["config"]["tokenizer_name"] = name
        pre_file.write_text(json.dumps(pre, indent=2) + "\n")


def load_saved(directory: str | pathlib.Path, vlm_dir: str | pathlib.Path):
    """LeRobot's own loaders on a saved directory, with the VLM (and tokenizer) redirected to
    the local `vlm_dir`: (policy, preprocessor, postprocessor)."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    config = PreTrainedConfig.from_pretrained(directory)
    config.vlm_model_name = str(vlm_dir)
    policy = SmolVLAPolicy.from_pretrained(directory, config=config).eval()
    pre, post = make_pre_post_processors(
        config, pretrained_path=str(directory),
        preprocessor_overrides={"tokenizer_processor": {"tokenizer_name": str(vlm_dir)}},
    )
    return policy, pre, post
