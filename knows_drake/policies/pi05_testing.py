"""Small random pi0.5 models and their pipelines, for tests and random-weight benchmarks.

lerobot knows only the full-size Gemma variants and cannot fetch the PaliGemma tokenizer here,
so a small pi0.5 of the same structure is built by patching its config factories, and a
word-level tokenizer stands in. Kept in the package, not in tests/, because
benchmarks/pi05_latency.py builds the same random models. Nothing here loads real weights.
"""

from __future__ import annotations

import contextlib
import re

import torch

from knows_drake.policies.interface import ACTION_SIZE, STATE_SIZE
from knows_drake.policies.pi05_config import AGENTVIEW_KEY, IMAGE_SIZE, STATE_KEY, WRIST_KEY


class WordTokenizer:
    """A stand-in for the PaliGemma tokenizer (google/paligemma-3b-pt-224, which these machines
    cannot download), for small random models and random-weight benchmarks only: one id per
    word, right-padded to max_length with 0. Real checkpoints load their own tokenizer."""

    def __call__(self, text, max_length, truncation, padding, padding_side, return_tensors):
        ids = torch.zeros(len(text), max_length, dtype=torch.long)
        mask = torch.zeros_like(ids)
        for row, line in enumerate(text):
            words = re.findall(r"\S+", line)[:max_length]
            codes = [2 + sum(map(ord, word)) % 5000 for word in words]
            ids[row, : len(codes)] = torch.tensor(codes)
            mask[row, : len(codes)] = 1
        return {"input_ids": ids, "attention_mask": mask}


@contextlib.contextmanager
def tiny_pi05_patches(
    *,
    vlm_width: int = 64,
    expert_width: int = 32,
    depth: int = 2,
    heads: int = 8,
    head_dim: int = 16,
    vision_width: int = 32,
    vision_layers: int = 1,
    patch_size: int = 14,
):
    """While active, lerobot's PI05Policy(config) builds a small random pi0.5 of the same
    structure: Gemma configs of `depth` layers, `heads` query heads and one KV head of
    `head_dim` (lerobot knows only gemma_300m / gemma_2b: get_gemma_config is replaced), a
    SigLIP of `vision_layers` layers (the PaliGemma default config is replaced) and the
    vision projector resized to the language width (lerobot hard-codes 2048,
    modeling_pi05.py:219). The vocabulary stays lerobot's hard-coded 257152 (its embedding
    tables dominate the size). With the default 224 px images and 14 px patches each camera
    gives 16 x 16 tokens, as the real model."""
    from unittest import mock

    from lerobot.policies.pi05 import modeling_pi05
    from torch import nn
    from transformers import PaliGemmaConfig
    from transformers.models.auto import CONFIG_MAPPING

    if heads != 8:
        raise ValueError("lerobot's joint attention path hard-codes 8 query heads")

    def gemma_config(variant):
        width = vlm_width if variant == "gemma_2b" else expert_width
        return modeling_pi05.GemmaConfig(
            width=width,
            depth=depth,
            mlp_dim=2 * width,
            num_heads=heads,
            num_kv_heads=1,
            head_dim=head_dim,
        )

    def paligemma_config():
        vision = dict(
            hidden_size=vision_width,
            num_hidden_layers=vision_layers,
            num_attention_heads=2,
            patch_size=patch_size,
            intermediate_size=2 * vision_width,
        )
        return PaliGemmaConfig(vision_config=vision)

    class TinyPaliGemmaWithExpert(modeling_pi05.PaliGemmaWithExpertModel):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            config = self.paligemma.config
            width = config.text_config.hidden_size
            config.vision_config.projection_dim = width
            projector = self.paligemma.model.multi_modal_projector
            projector.linear = nn.Linear(config.vision_config.hidden_size, width)

    configs = {"paligemma": paligemma_config, "gemma": CONFIG_MAPPING["gemma"]}
    with (
        mock.patch.object(modeling_pi05, "get_gemma_config", gemma_config),
        mock.patch.object(modeling_pi05, "CONFIG_MAPPING", configs),
        mock.patch.object(modeling_pi05, "PaliGemmaWithExpertModel", TinyPaliGemmaWithExpert),
    ):
        yield


def libero_pi05_config(**fields):
    """A PI05Config with the LIBERO checkpoints' features (two 224 px cameras, 8-D state, 7-D
    action), on the CPU in float32 unless `fields` say otherwise."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05.modeling_pi05 import PI05Config

    image = PolicyFeature(type=FeatureType.VISUAL, shape=(3, IMAGE_SIZE, IMAGE_SIZE))
    defaults = dict(
        device="cpu",
        dtype="float32",
        input_features={
            AGENTVIEW_KEY: image,
            WRIST_KEY: image,
            STATE_KEY: PolicyFeature(type=FeatureType.STATE, shape=(STATE_SIZE,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_SIZE,))},
    )
    return PI05Config(**{**defaults, **fields})


def tiny_pi05_policy(config=None, *, seed: int = 0, attention_gain: float = 1.5, **sizes):
    """A small random lerobot PI05Policy (eval mode) of `tiny_pi05_patches(**sizes)` for
    `config` (default: libero_pi05_config()); weights drawn under torch.manual_seed(seed).

    Two departures from lerobot's initialisation, so that tests can tell right from wrong: the
    q/k projections of both Gemma stacks are redrawn with std attention_gain / sqrt(width)
    (at transformers' 0.02 every head attends almost uniformly, and a wrong position or key set
    would change the probabilities by little), and the AdaRMS modulation (zero at init) is
    randomised, so that the time conditioning changes what the expert attention receives."""
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    config = config if config is not None else libero_pi05_config()
    with tiny_pi05_patches(**sizes), _seeded(seed):
        policy = PI05Policy(config)
    with torch.no_grad(), _seeded(seed + 1):
        for name, parameter in policy.named_parameters():
            if ".dense." in name and "layernorm" in name:
                parameter.normal_(0.0, 0.05)
            elif ("language_model" in name or "gemma_expert" in name) and name.endswith(
                ("q_proj.weight", "k_proj.weight")
            ):
                parameter.normal_(0.0, attention_gain / parameter.shape[1] ** 0.5)
    return policy.eval()


@contextlib.contextmanager
def _seeded(seed: int):
    state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        yield
    finally:
        torch.random.set_rng_state(state)


def make_pi05_processors(config, dataset_stats, tokenizer):
    """Fresh pi0.5 pipelines as lerobot's make_pi05_pre_post_processors builds them
    (processor_pi05.py:91-155), but with a given tokenizer object instead of fetching
    google/paligemma-3b-pt-224: for tests with small random models."""
    from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
    from lerobot.processor import (
        AbsoluteActionsProcessorStep,
        RelativeActionsProcessorStep,
        TokenizerProcessorStep,
        make_default_policy_processor_steps,
        make_policy_processor_pipelines,
    )

    relative = RelativeActionsProcessorStep(
        enabled=config.use_relative_actions,
        exclude_joints=getattr(config, "relative_exclude_joints", []),
        action_names=getattr(config, "action_feature_names", None),
    )
    steps = make_default_policy_processor_steps(config, dataset_stats)
    inputs = [
        steps.rename_observations,
        steps.add_batch_dim,
        relative,
        steps.normalize,
        Pi05PrepareStateTokenizerProcessorStep(max_state_dim=config.max_state_dim),
        TokenizerProcessorStep(
            tokenizer=tokenizer,
            max_length=config.tokenizer_max_length,
            padding_side="right",
            padding="max_length",
        ),
        steps.to_device,
    ]
    outputs = [
        steps.unnormalize,
        AbsoluteActionsProcessorStep(enabled=config.use_relative_actions, relative_step=relative),
        steps.to_cpu,
    ]
    return make_policy_processor_pipelines(input_steps=inputs, output_steps=outputs)


__all__ = [
    "WordTokenizer",
    "libero_pi05_config",
    "make_pi05_processors",
    "tiny_pi05_patches",
    "tiny_pi05_policy",
]
