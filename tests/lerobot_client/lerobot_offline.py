"""Two patches that let LeRobot 0.6.1 load this repo's small pi0 / pi0.5 directories
offline. Both change what LeRobot *loads*, not how its server or client behave.

1. `use_local_tokenizer`: LeRobot's `TokenizerProcessorStep` loads the tokenizer its
   saved preprocessor names (google/paligemma-3b-pt-224) from the hub. The patch makes
   `AutoTokenizer.from_pretrained` (as the processor module sees it) return a local
   tokenizer.json instead: the policy directory's own `tokenizer.json` when the policy
   being loaded has one (models/demo does), else the given default (the fixtures'
   tests/fixtures/lerobot/tokenizer.json). tests/reference/make_fixtures.py does the
   same with the tokenizer it builds.

2. `fit_pi_models_to_checkpoints`: LeRobot builds pi0 / pi0.5 only at the real sizes
   (gemma_2b, gemma_300m, SigLIP So400m, a 257152-token vocabulary). The patch wraps
   `PI0Policy.from_pretrained` / `PI05Policy.from_pretrained` so that, while a local
   directory is loaded, the model is built at the dimensions of that directory's
   model.safetensors (the same thing make_fixtures.py's and bench_lerobot.py's
   `shrink` functions do with fixed numbers), and then checks that every tensor of the
   file was really loaded: LeRobot's `from_pretrained` catches a failed
   `load_state_dict` and returns a randomly initialised model with only a printed
   warning. A checkpoint at the real sizes loads unchanged.

Dimensions are read from tensor shapes: Gemma stacks are multi-query (one K/V head),
so K's rows are the head width; SigLIP heads are 72 wide when the width allows it
(So400m and the fixtures), else 64 (vla-serve's `small` preset: 384 = 6 x 64);
`VLA_SIGLIP_HEAD_DIM` overrides.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

_state = threading.local()
_applied: set[str] = set()

VISION = "model.paligemma_with_expert.paligemma.model.vision_tower.vision_model."
LANGUAGE = "model.paligemma_with_expert.paligemma.model.language_model."
EXPERT = "model.paligemma_with_expert.gemma_expert."


def set_offline_env(env: dict | None = None) -> dict:
    """The hub-offline variables, set in `env` (default: os.environ)."""
    env = os.environ if env is None else env
    env["HF_HUB_OFFLINE"] = "1"
    env["TRANSFORMERS_OFFLINE"] = "1"
    env["HF_DATASETS_OFFLINE"] = "1"
    env.setdefault("TOKENIZERS_PARALLELISM", "false")
    return env


def _current_dir() -> Path | None:
    return getattr(_state, "policy_dir", None)


def load_tokenizer(path: str | Path):
    """A `PreTrainedTokenizerFast` over a tokenizer.json, with the special tokens it
    declares under Gemma's names (<pad>, <eos>, <bos>, <unk>) when present."""
    import transformers

    path = Path(path)
    added = {t["content"] for t in json.loads(path.read_text()).get("added_tokens", [])}
    special = {
        k: v
        for k, v in dict(bos_token="<bos>", eos_token="<eos>", pad_token="<pad>", unk_token="<unk>").items()
        if v in added
    }
    return transformers.PreTrainedTokenizerFast(tokenizer_file=str(path), **special)


def use_local_tokenizer(default_tokenizer: str | Path | None) -> None:
    if "tokenizer" in _applied:
        return
    import lerobot.processor.tokenizer_processor as tp

    inner = tp.AutoTokenizer.from_pretrained
    default = Path(default_tokenizer) if default_tokenizer else None

    def from_pretrained(name, *args, **kwargs):
        local = Path(str(name))
        if local.is_dir() and (local / "tokenizer.json").exists():
            return load_tokenizer(local / "tokenizer.json")
        current = _current_dir()
        if current is not None and (current / "tokenizer.json").exists():
            return load_tokenizer(current / "tokenizer.json")
        if default is not None:
            return load_tokenizer(default)
        return inner(name, *args, **kwargs)

    class _Auto:  # stands in for transformers.AutoTokenizer inside the processor module only
        pass

    _Auto.from_pretrained = staticmethod(from_pretrained)
    tp.AutoTokenizer = _Auto
    _applied.add("tokenizer")


def checkpoint_dims(policy_dir: str | Path) -> dict:
    """The stacks' dimensions of a LeRobot pi0 / pi0.5 model.safetensors."""
    from safetensors import safe_open

    with safe_open(str(Path(policy_dir) / "model.safetensors"), "pt") as f:
        shapes = {k: list(f.get_slice(k).get_shape()) for k in f.keys()}

    def depth(prefix: str) -> int:
        n = 0
        while any(k.startswith(f"{prefix}{n}.") for k in shapes):
            n += 1
        return n

    def gemma(prefix: str) -> dict:
        q = shapes[f"{prefix}layers.0.self_attn.q_proj.weight"]
        k = shapes[f"{prefix}layers.0.self_attn.k_proj.weight"]
        gate = shapes[f"{prefix}layers.0.mlp.gate_proj.weight"]
        head_dim = k[0]
        return dict(width=q[1], depth=depth(f"{prefix}layers."), mlp_dim=gate[0], num_heads=q[0] // head_dim,
                    num_kv_heads=1, head_dim=head_dim)

    patch = shapes[f"{VISION}embeddings.patch_embedding.weight"]
    pos = shapes[f"{VISION}embeddings.position_embedding.weight"]
    fc1 = shapes[f"{VISION}encoder.layers.0.mlp.fc1.weight"]
    width = patch[0]
    head = int(os.environ.get("VLA_SIGLIP_HEAD_DIM", "0")) or (72 if width % 72 == 0 else 64)
    side = round(pos[0] ** 0.5)
    vocab_key = f"{LANGUAGE}embed_tokens.weight"
    lm_head = "model.paligemma_with_expert.paligemma.lm_head.weight"
    vocab = shapes[vocab_key][0] if vocab_key in shapes else shapes[lm_head][0]
    expert_head = shapes.get(f"{EXPERT}lm_head.weight")
    return dict(
        vision=dict(hidden_size=width, num_hidden_layers=depth(f"{VISION}encoder.layers."), intermediate_size=fc1[0],
                    num_attention_heads=width // head, patch_size=patch[-1], image_size=side * patch[-1]),
        vlm=gemma(f"{LANGUAGE}"),
        expert=gemma(f"{EXPERT}model."),
        vocab=vocab,
        expert_vocab=expert_head[0] if expert_head else None,
        tensors=len(shapes),
    )


REAL = dict(vocab=257152, vision_width=1152)


def fit_pi_models_to_checkpoints() -> None:
    if "dims" in _applied:
        return
    import torch
    from safetensors.torch import load_file

    from lerobot.policies import pi_gemma
    from lerobot.policies.pi0 import modeling_pi0
    from lerobot.policies.pi05 import modeling_pi05

    def dims():
        return getattr(_state, "dims", None)

    for module in (modeling_pi0, modeling_pi05):
        real_gemma = module.get_gemma_config

        def get_gemma_config(variant, m=module, real=real_gemma):
            d = dims()
            if d is None:
                return real(variant)
            return m.GemmaConfig(**d["vlm" if variant == "gemma_2b" else "expert"])

        module.get_gemma_config = get_gemma_config

        real_expert_cls = module.PiGemmaForCausalLM

        def expert_cls(config, real=real_expert_cls):
            d = dims()
            if d is not None and d["expert_vocab"] is not None:
                config.vocab_size = d["expert_vocab"]
            return real(config)

        module.PiGemmaForCausalLM = expert_cls

    cls = pi_gemma.PaliGemmaForConditionalGenerationWithPiGemma
    real_init = cls.__init__

    def init(self, config):
        d = dims()
        if d is not None:
            for k, v in d["vision"].items():
                setattr(config.vision_config, k, v)
            config.vision_config.projection_dim = d["vlm"]["width"]
            config.text_config.vocab_size = d["vocab"]
            config._vocab_size = d["vocab"]  # noqa: SLF001
            config.image_token_index = d["vocab"]
        real_init(self, config)

    cls.__init__ = init

    for policy_cls in (modeling_pi0.PI0Policy, modeling_pi05.PI05Policy):
        real_fp = policy_cls.from_pretrained.__func__

        def from_pretrained(klass, pretrained_name_or_path, *args, _real=real_fp, **kwargs):
            path = Path(str(pretrained_name_or_path))
            if not (path / "model.safetensors").exists():
                return _real(klass, pretrained_name_or_path, *args, **kwargs)
            _state.policy_dir = path
            _state.dims = checkpoint_dims(path)
            try:
                policy = _real(klass, pretrained_name_or_path, *args, **kwargs)
            finally:
                _state.dims = None
            # LeRobot swallows a failed load_state_dict; refuse a model that is not the file's.
            want = load_file(str(path / "model.safetensors"))
            have = policy.state_dict()
            bad = [k for k, v in want.items() if k not in have or have[k].shape != v.shape
                   or not torch.equal(have[k].to(v.dtype), v)]
            if bad:
                raise RuntimeError(f"{path}: {len(bad)} of {len(want)} tensors were not loaded, e.g. {bad[:3]}")
            return policy

        policy_cls.from_pretrained = classmethod(from_pretrained)
    _applied.add("dims")


def apply_all(default_tokenizer: str | Path | None) -> None:
    set_offline_env()
    use_local_tokenizer(default_tokenizer)
    fit_pi_models_to_checkpoints()
