"""pi0.5 (lerobot 0.6.1's PI05Policy) behind the Policy interface.

`Pi05Policy` wraps a lerobot `PI05Policy` with its pre/post-processor pipelines:

* Loading (`Pi05Policy.from_pretrained`, `load_pi05_weights`): lerobot's
  `PI05Policy.from_pretrained` returns a RANDOMLY initialised model, with a print, when
  `model.safetensors` cannot be fetched or `load_state_dict` fails (modeling_pi05.py:810-813,
  859-860). Here the weights file is resolved first (missing: `Pi05WeightsError`), the model's
  keys are checked against the file's (after lerobot's own key fixing), every tensor's shape is
  checked, and tensors are compared value for value against the file (a sample, or all of
  them). The processors' normalisation statistics are checked too: lerobot's normaliser leaves a
  feature without statistics unchanged, silently.
* Observations (`observation_to_batch`): our upright images -> the LIBERO checkpoints' camera
  convention (see there), resized to 224 px, float CHW in [0, 1]; 8-D state; the instruction as
  `task`.
* Actions: `infer` returns the whole predicted chunk, `chunk_length = config.chunk_size` actions
  (50 for the LIBERO checkpoints), un-normalised by the post-processor to LIBERO's action space
  and clipped to [-1, 1] as LIBERO's controller clips them; the caller (systems/vla_policy.py)
  executes the first `actions_per_chunk` of each (openpi executes 5; lerobot's own queue would
  execute `config.n_action_steps`, exposed as `executed_by_lerobot`).
* Determinism: flow matching starts from Gaussian noise. `infer` draws that noise from a CPU
  torch.Generator re-seeded with `seed` at every `reset()` and hands it to
  `predict_action_chunk(noise=...)`, so an episode is reproducible and independent of the
  global RNG and of the device. Eval mode throughout (no dropout).
* Attention: lerobot forces the eager attention implementation on both Gemma stacks at every
  inference (modeling_pi05.py:645 for the PaliGemma language model before the prefix pass,
  :693 for the expert before each denoising step). With `attention="sdpa"` (default) a forward
  pre-hook on every attention module of both stacks sets its config back to SDPA just before the
  module runs (the 4-D masks pass through transformers' mask creation unchanged either way, so
  only the kernel changes), and hands it lerobot's float32 additive mask in the module's dtype
  (`sdpa_mask`: CUDA's fused kernel refuses a bf16 query with a float32 bias);
  `attention="eager"` leaves lerobot's behaviour.
* Extraction context: for each hooked layer, forward pre-hooks on the two attention modules
  (`...language_model.layers[i].self_attn`, `...gemma_expert.model.layers[i].self_attn`)
  capture what they receive: the normed hidden states, position ids and 4-D mask of the prefix
  pass, and of the expert's LAST denoising step (each step overwrites the previous one). The
  chunk carries them as `Pi05LayerInputs`; `knows_drake.attention.extraction.pi05_grid`
  recomputes a head's grid from them.
* Compiled inference (`compile_mode`, one of PI05_COMPILE_MODES; default "none", the eager path
  above): the chunk runs as one static function of tensors (`pi05_compiled.StaticChunk`: the
  same modules in lerobot's order, bitwise equal to the eager path when uncompiled) under
  torch.compile ("default", "reduce-overhead", "max-autotune") or recorded into one CUDA graph
  ("cudagraphs"). The noise is a graph input; the hooked layers' attention inputs are graph
  outputs (no hooks fire), cloned out of graph memory. Warm-up (compile / capture) runs once,
  at construction, on a blank observation; its time is `warmup_s`. The attention kernel is
  fixed then, and a call at other shapes (noise, batch, tokens) is refused with
  `Pi05CompileError` instead of recompiling. `attention_reader` then recomputes the one head
  through a compiled / captured function of its own (`pi05_compiled.CompiledGrid`, warmed up
  when the reader is made, `extraction_warmup_s`).
"""

from __future__ import annotations

import contextlib
import io
import logging
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from knows_drake.attention.extraction import Pi05LayerInputs, _pi05_context, pi05_grid
from knows_drake.policies.interface import (
    ACTION_SIZE,
    STATE_SIZE,
    ActionChunk,
    Observation,
    TokenLayout,
)
from knows_drake.policies.pi05_compiled import (
    CompiledChunk,
    CompiledGrid,
    Pi05CompileError,
    sdpa_mask,
)
from knows_drake.policies.pi05_config import (
    AGENTVIEW_KEY,
    CAMERA_KEYS,
    IMAGE_SIZE,
    PI05_ATTENTION_KERNELS,
    PI05_COMPILE_MODES,
    STATE_KEY,
    TASK_KEY,
    WEIGHTS_FILE,
    WRIST_KEY,
)

logger = logging.getLogger(__name__)


class Pi05WeightsError(RuntimeError):
    """The pi0.5 weights (or normalisation statistics) did not load: refusing a random model."""


# ------------------------------------------------------------------ observations


def to_checkpoint_image(rgb: np.ndarray, *, upright: bool = True) -> np.ndarray:
    """An (H, W, 3) camera image in the orientation the LIBERO checkpoints were trained on.

    The LIBERO datasets (and lerobot's LiberoProcessorStep, openpi's LIBERO client) rotate
    robosuite's camera observations by 180 degrees. robosuite's observations are our upright
    images flipped vertically (OpenGL row order; knows_drake/sim/libero_scene.py), so from an
    upright image the checkpoint's picture is rot180(upright[::-1]) = upright[:, ::-1]: a
    left-right mirror. `upright=False` takes an image already in robosuite's convention and
    rotates it by 180 degrees.
    """
    image = np.asarray(rgb)
    robosuite = image[::-1] if upright else image
    return robosuite[::-1, ::-1]


def grid_to_upright(grid: np.ndarray) -> np.ndarray:
    """A (rows, cols) attention grid of a checkpoint image (`to_checkpoint_image` of an upright
    image) in the upright image's orientation (the inverse mirror)."""
    return np.ascontiguousarray(np.asarray(grid)[..., :, ::-1])


def _image_tensor(rgb: np.ndarray, size: int, upright: bool) -> torch.Tensor:
    from lerobot.policies.common.vla_utils import resize_with_pad_torch

    image = np.ascontiguousarray(to_checkpoint_image(rgb, upright=upright))
    chw = torch.from_numpy(image).permute(2, 0, 1).to(torch.float32) / 255.0
    if chw.shape[-2:] != (size, size):
        # openpi's / lerobot's resize (bilinear, aspect kept, centred black padding)
        chw = resize_with_pad_torch(chw[None], size, size)[0]
    return chw.contiguous()


def observation_to_batch(
    observation: Observation, *, image_size: int = IMAGE_SIZE, upright: bool = True
) -> dict[str, Any]:
    """Our Observation -> the unbatched frame lerobot's pi0.5 pre-processor takes:
    `observation.images.image` (agent view) and `observation.images.image2` (wrist), each
    (3, image_size, image_size) float32 in [0, 1] in the checkpoints' orientation
    (`to_checkpoint_image`); `observation.state` (8,) float32; `task` the instruction."""
    return {
        AGENTVIEW_KEY: _image_tensor(observation.agentview_rgb, image_size, upright),
        WRIST_KEY: _image_tensor(observation.wrist_rgb, image_size, upright),
        STATE_KEY: torch.as_tensor(np.asarray(observation.state, dtype=np.float32)),
        TASK_KEY: observation.instruction,
    }


# ------------------------------------------------------------------ loading, verified


def resolve_weights_file(pretrained, *, local_files_only=False) -> Path:
    """The `model.safetensors` of a local checkpoint folder or a hub id (downloaded/cached by
    huggingface_hub); Pi05WeightsError if there is none."""
    path = Path(pretrained)
    if path.is_dir():
        file = path / WEIGHTS_FILE
        if not file.is_file():
            raise Pi05WeightsError(f"{path} has no {WEIGHTS_FILE}: refusing random pi0.5 weights")
        return file
    if path.exists() or str(pretrained).count("/") != 1:
        raise Pi05WeightsError(f"{pretrained} is neither a checkpoint folder nor a hub id")
    from huggingface_hub import hf_hub_download

    try:
        return Path(
            hf_hub_download(str(pretrained), WEIGHTS_FILE, local_files_only=local_files_only)
        )
    except Exception as error:  # noqa: BLE001 - any failure means no weights
        raise Pi05WeightsError(f"could not fetch {WEIGHTS_FILE} of {pretrained}: {error}") from None


def verify_weights(policy, weights_file, *, values: str = "sample") -> None:
    """Pi05WeightsError unless `policy` (a PI05Policy) holds exactly the file's weights.

    Keys: every key of the model's state dict must come from the file after lerobot's own key
    fixing (PI05Policy._fix_pytorch_state_dict_keys, then the "model." prefix), except
    parameters tied to (sharing storage with) one that does; no file key may be left over.
    Shapes: all. Values: `values="sample"` compares about 16 tensors spread over the model
    (vision tower, both Gemma stacks, the action projections), `"all"` every tensor (slow for
    the 3B model), each after casting the file's tensor to the parameter's dtype, exactly.
    """
    from safetensors import safe_open

    if values not in ("sample", "all"):
        raise ValueError(f"values must be 'sample' or 'all', got {values!r}")
    with safe_open(str(weights_file), framework="pt") as file:
        file_keys = list(file.keys())
        placeholders = {key: torch.empty(0) for key in file_keys}
        fixed = policy._fix_pytorch_state_dict_keys(placeholders, policy.config)
        # lerobot's fixing may add copies (lm_head -> embed_tokens): remember each key's source
        source = {}
        for key in fixed:
            name = key if key.startswith("model.") else f"model.{key}"
            origin = key if key in placeholders else _lm_head_source(key, file_keys)
            source[name] = origin
        state = policy.state_dict()
        missing = [k for k in state if k not in source]
        storage = {}
        for key in source:
            if key in state:
                storage.setdefault(state[key].untyped_storage().data_ptr(), key)
        untied = [k for k in missing if state[k].untyped_storage().data_ptr() not in storage]
        unexpected = [k for k in source if k not in state]
        if untied or unexpected:
            raise Pi05WeightsError(
                f"{weights_file} does not match the pi0.5 model: {len(untied)} model tensors not "
                f"in the file (e.g. {untied[:3]}), {len(unexpected)} file tensors not in the "
                f"model (e.g. {unexpected[:3]})"
            )
        for key, origin in source.items():
            shape = tuple(file.get_slice(origin).get_shape())
            if shape != tuple(state[key].shape):
                raise Pi05WeightsError(
                    f"{key}: {tuple(state[key].shape)} in the model, {shape} in {weights_file}"
                )
        keys = sorted(source)
        if values == "sample":
            keys = _sample_keys(keys)
        for key in keys:
            expected = file.get_tensor(source[key]).to(state[key].dtype)
            if not torch.equal(expected, state[key].detach().cpu()):
                raise Pi05WeightsError(
                    f"{key} differs from {weights_file}: the weights did not load (lerobot falls "
                    "back to random initialisation silently)"
                )


def _lm_head_source(key: str, file_keys) -> str:
    for candidate in file_keys:
        if candidate.endswith("paligemma.lm_head.weight"):
            return candidate
    raise Pi05WeightsError(f"cannot tell which file tensor {key} was made from")


def _sample_keys(keys: list[str], count: int = 16) -> list[str]:
    chosen = {keys[i] for i in np.linspace(0, len(keys) - 1, min(count, len(keys))).astype(int)}
    for part in ("action_in_proj", "action_out_proj", "time_mlp_in", "input_layernorm.dense"):
        chosen.update([k for k in keys if part in k][:1])
    return sorted(chosen)


def load_pi05_weights(
    pretrained,
    *,
    device: str | None = None,
    dtype: str | None = None,
    local_files_only: bool = False,
    verify: str = "sample",
):
    """A lerobot PI05Policy (eval mode) from a checkpoint folder or hub id whose weights are
    verified to have loaded (`verify_weights`); Pi05WeightsError otherwise, with what lerobot
    printed while loading. `dtype` ("float32" / "bfloat16") overrides the checkpoint config's.

    No `revision`: lerobot 0.6.1 fetches the weights file without it (modeling_pi05.py:795-805
    reads revision from **kwargs, which never holds it), so a pinned revision would load the
    main branch's weights. To pin one, download the snapshot to a folder and pass the folder.
    """
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.pi05.modeling_pi05 import PI05Config, PI05Policy

    weights = resolve_weights_file(pretrained, local_files_only=local_files_only)
    config = PreTrainedConfig.from_pretrained(str(pretrained), local_files_only=local_files_only)
    if not isinstance(config, PI05Config):
        raise Pi05WeightsError(f"{pretrained} is a {type(config).__name__}, not a pi0.5 config")
    if device is not None:
        config.device = device
    if dtype is not None:
        config.dtype = dtype
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):  # lerobot prints a disclaimer and its progress
        policy = PI05Policy.from_pretrained(
            str(pretrained), config=config, local_files_only=local_files_only
        )
    try:
        verify_weights(policy, weights, values=verify)
    except Pi05WeightsError as error:
        raise Pi05WeightsError(f"{error}\nlerobot said:\n{printed.getvalue()[-2000:]}") from None
    return policy.eval()


def load_processors(pretrained, config, *, preprocessor_overrides=None):
    """lerobot's saved pre/post-processor pipelines of a checkpoint (make_pre_post_processors),
    their device set to the policy's; Pi05WeightsError if a normalised feature has no
    statistics. `preprocessor_overrides` are merged in (e.g. {"tokenizer_processor":
    {"tokenizer": a_tokenizer}} to use a local tokenizer instead of fetching
    google/paligemma-3b-pt-224)."""
    from lerobot.policies.factory import make_pre_post_processors

    overrides = {"device_processor": {"device": str(config.device)}}
    for key, value in (preprocessor_overrides or {}).items():
        overrides[key] = {**overrides.get(key, {}), **value}
    preprocessor, postprocessor = make_pre_post_processors(
        config, pretrained_path=str(pretrained), preprocessor_overrides=overrides
    )
    check_normalisation(preprocessor, postprocessor, config)
    return preprocessor, postprocessor


def check_normalisation(preprocessor, postprocessor, config) -> None:
    """Pi05WeightsError unless the state is normalised and the action un-normalised with
    statistics (lerobot passes a feature through unchanged when its statistics are missing)."""
    from lerobot.configs import NormalizationMode
    from lerobot.processor import NormalizerProcessorStep, UnnormalizerProcessorStep

    needs = {
        STATE_KEY: (preprocessor, NormalizerProcessorStep, "STATE"),
        "action": (postprocessor, UnnormalizerProcessorStep, "ACTION"),
    }
    for key, (pipeline, kind, feature_type) in needs.items():
        mode = config.normalization_mapping.get(feature_type)
        if mode in (None, NormalizationMode.IDENTITY):
            continue
        steps = [step for step in pipeline.steps if isinstance(step, kind)]
        if not steps or not any(key in step._tensor_stats for step in steps):
            raise Pi05WeightsError(
                f"no {mode.value} statistics for {key!r} in the {kind.__name__}: the checkpoint's "
                "processor files did not load"
            )


# ------------------------------------------------------------------ the policy interface


class Pi05Policy:
    """The Policy interface over lerobot's PI05Policy (see the module docstring).

    `policy` is a PI05Policy; `preprocessor` / `postprocessor` its lerobot pipelines.
    `hooked_layers`: layer indices (or "all") whose attention inputs each chunk carries.
    `attention`: "sdpa" (fused, default) or "eager" (lerobot's); it may be changed between
    calls, except under a compiled mode. `seed`: the noise seed applied at each reset(). `clip`:
    clip actions to [-1, 1]. `compile_mode`: one of PI05_COMPILE_MODES ("none": lerobot's eager
    path; see the module docstring), warmed up here. The wrapper hooks the PI05Policy's
    attention modules: one wrapper per PI05Policy at a time (close() removes the hooks).
    """

    def __init__(
        self,
        policy,
        preprocessor,
        postprocessor,
        *,
        hooked_layers=(),
        attention: str = "sdpa",
        seed: int = 0,
        clip: bool = True,
        compile_mode: str = "none",
    ):
        if compile_mode not in PI05_COMPILE_MODES:
            raise ValueError(
                f"compile_mode must be one of {PI05_COMPILE_MODES}, got {compile_mode!r}"
            )
        if getattr(policy, "_knows_drake_wrapper", False):
            raise ValueError("this PI05Policy is already wrapped: close() the other Pi05Policy")
        self.policy = policy.eval()
        self.config = policy.config
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.attention = attention
        self._check_attention()
        self.seed = int(seed)
        self.clip = clip
        self.chunk_length = int(self.config.chunk_size)
        self.executed_by_lerobot = int(self.config.n_action_steps)
        model = self.model  # PaliGemmaWithExpertModel
        self._vlm_layers = model.paligemma.model.language_model.layers
        self._expert_layers = model.gemma_expert.model.layers
        depth = len(self._vlm_layers)
        if len(self._expert_layers) != depth:
            raise ValueError("the PaliGemma and expert stacks differ in depth")
        if hooked_layers == "all":
            hooked_layers = range(depth)
        self.hooked_layers = tuple(int(i) for i in hooked_layers)
        for index in self.hooked_layers:
            if not 0 <= index < depth:
                raise ValueError(f"no layer {index}; the model has {depth}")
        self._check_features()
        self._handles = []
        for layers in (self._vlm_layers, self._expert_layers):
            for layer in layers:
                self._handles.append(
                    layer.self_attn.register_forward_pre_hook(self._pin_attention, with_kwargs=True)
                )
        for index in self.hooked_layers:
            for stream, layers in (("prefix", self._vlm_layers), ("suffix", self._expert_layers)):
                hook = self._capture(index, stream)
                self._handles.append(
                    layers[index].self_attn.register_forward_pre_hook(hook, with_kwargs=True)
                )
        self._captured: dict[tuple[int, str], dict] = {}
        self._suffix_calls: dict[int, int] = {}
        self._cast_mask = None
        policy._knows_drake_wrapper = True
        self.reset()
        self.compile_mode = compile_mode
        self._compiled: CompiledChunk | None = None
        self._warmup_inputs: dict[int, Pi05LayerInputs] = {}
        self._warmup_prefix_length: int | None = None
        self.warmup_s: float | None = None
        self.extraction_warmup_s: dict[tuple[int, int, str], float] = {}
        if compile_mode != "none":
            try:
                self._warm_up()
            except BaseException:
                self.close()
                raise

    # -------------------------------------------------------------- construction

    @classmethod
    def from_pretrained(
        cls,
        pretrained,
        *,
        device: str | None = None,
        dtype: str | None = None,
        local_files_only: bool = False,
        verify: str = "sample",
        preprocessor_overrides: Mapping | None = None,
        **options,
    ) -> Pi05Policy:
        """From a checkpoint folder or hub id (e.g. lerobot/pi05_libero_finetuned), weights
        and normalisation statistics verified (Pi05WeightsError otherwise); `options` as
        Pi05Policy's (hooked_layers, attention, seed, clip, compile_mode)."""
        policy = load_pi05_weights(
            pretrained,
            device=device,
            dtype=dtype,
            local_files_only=local_files_only,
            verify=verify,
        )
        preprocessor, postprocessor = load_processors(
            pretrained, policy.config, preprocessor_overrides=preprocessor_overrides
        )
        return cls(policy, preprocessor, postprocessor, **options)

    @property
    def model(self):
        """The PaliGemmaWithExpertModel (the module pi05_grid takes)."""
        return self.policy.model.paligemma_with_expert

    @property
    def device(self) -> torch.device:
        return next(self.policy.parameters()).device

    def close(self) -> None:
        """Remove the hooks (the wrapped PI05Policy is lerobot's own again)."""
        for handle in self._handles:
            handle.remove()
        self._handles = []
        self._compiled = None  # its graphs' memory goes with it
        self._warmup_inputs = {}
        self.policy._knows_drake_wrapper = False

    # -------------------------------------------------------------- compiled inference

    def _warm_up(self) -> None:
        """Compile / capture the chunk at the shapes of a blank observation (all observations
        give the same: images resized to the checkpoint's resolution, language padded to the
        tokenizer's max length) with zero noise (the seeded generator is not advanced)."""
        resolution = self.config.image_resolution[0]
        blank = np.zeros((resolution, resolution, 3), np.uint8)
        observation = Observation(blank, blank, np.zeros(STATE_SIZE), "warm up")
        batch = self.preprocessor(observation_to_batch(observation, image_size=resolution))
        shape = (1, self.config.chunk_size, self.config.max_action_dim)
        noise = torch.zeros(shape, dtype=torch.float32, device=self.device)
        compiled = CompiledChunk(
            self.policy,
            mode=self.compile_mode,
            hooked_layers=self.hooked_layers,
            attention=self.attention,
        )
        self.warmup_s = compiled.warm_up(batch, noise)
        self._compiled = compiled
        _, self._warmup_inputs = compiled(batch, noise)
        self._warmup_prefix_length = self._prefix_length(batch)
        logger.info(
            "pi0.5 compile mode %r (%s attention): warm-up %.1f s",
            self.compile_mode,
            self.attention,
            self.warmup_s,
        )

    @property
    def compile_report(self) -> dict:
        """The compile mode, the attention kernel, the warm-up seconds of the chunk and of each
        (layer, head, camera) extractor made so far."""
        return {
            "compile_mode": self.compile_mode,
            "attention": self.attention,
            "warmup_s": self.warmup_s,
            "extraction_warmup_s": {
                f"{layer},{head},{camera}": seconds
                for (layer, head, camera), seconds in self.extraction_warmup_s.items()
            },
        }

    # -------------------------------------------------------------- layout

    def _check_features(self):
        features = list(self.config.image_features)
        for key in CAMERA_KEYS.values():
            if key not in features:
                raise ValueError(f"the checkpoint has no image feature {key!r}: {features}")
        state = self.config.input_features.get(STATE_KEY)
        if state is not None and tuple(state.shape) != (STATE_SIZE,):
            raise ValueError(f"the checkpoint's state is {tuple(state.shape)}, not ({STATE_SIZE},)")
        action = self.config.output_features["action"]
        if tuple(action.shape) != (ACTION_SIZE,):
            raise ValueError(f"the checkpoint's action is {tuple(action.shape)}, not 7-D")

    def _layout(self, prefix_length: int) -> TokenLayout:
        """Prefix order as PI05Policy._preprocess_images builds it: the image features present in
        the batch in config order (ours: both cameras), then empty cameras, then language."""
        vision = self.model.paligemma.config.vision_config
        side = vision.image_size // vision.patch_size
        tokens = side * side
        present = [k for k in self.config.image_features if k in CAMERA_KEYS.values()]
        ranges, grids = {}, {}
        for camera, key in CAMERA_KEYS.items():
            start = present.index(key) * tokens
            ranges[camera], grids[camera] = (start, start + tokens), (side, side)
        return TokenLayout(
            vision=ranges,
            grid=grids,
            action_queries=(prefix_length, prefix_length + self.chunk_length),
        )

    # -------------------------------------------------------------- hooks

    def _pin_attention(self, module, args, kwargs):
        if module.config._attn_implementation != self.attention:
            module.config._attn_implementation = self.attention
        if self.attention != "sdpa":
            return None
        mask = kwargs.get("attention_mask")
        dtype = module.q_proj.weight.dtype
        if mask is None or mask.dtype in (torch.bool, dtype):
            return None
        if self._cast_mask is None or self._cast_mask[0] is not mask:
            self._cast_mask = (mask, sdpa_mask(mask, dtype))  # the same mask enters every layer
        return args, {**kwargs, "attention_mask": self._cast_mask[1]}

    def _capture(self, index, stream):
        def hook(module, args, kwargs):
            hidden = args[0] if args else kwargs["hidden_states"]
            self._captured[(index, stream)] = {
                "hidden": hidden.detach(),
                "position_ids": kwargs.get("position_ids").detach(),
                "mask": kwargs.get("attention_mask"),
            }
            if stream == "suffix":
                self._suffix_calls[index] = self._suffix_calls.get(index, 0) + 1
            return None

        return hook

    def _layer_inputs(self) -> dict[int, Pi05LayerInputs]:
        inputs = {}
        for index in self.hooked_layers:
            prefix, suffix = self._captured[(index, "prefix")], self._captured[(index, "suffix")]
            steps = self._suffix_calls[index]
            if steps != self.config.num_inference_steps:
                raise RuntimeError(
                    f"layer {index}'s expert ran {steps} times, expected "
                    f"{self.config.num_inference_steps} denoising steps"
                )
            inputs[index] = Pi05LayerInputs(
                prefix_hidden=prefix["hidden"],
                prefix_position_ids=prefix["position_ids"],
                prefix_attention_mask=prefix["mask"],
                suffix_hidden=suffix["hidden"],
                suffix_position_ids=suffix["position_ids"],
                suffix_attention_mask=suffix["mask"],
                denoising_steps=steps,
            )
        return inputs

    # -------------------------------------------------------------- Policy

    def _check_attention(self):
        if self.attention not in PI05_ATTENTION_KERNELS:
            raise ValueError(
                f"attention must be one of {PI05_ATTENTION_KERNELS}, got {self.attention!r}"
            )
        compiled = getattr(self, "_compiled", None)
        if compiled is not None and self.attention != compiled.attention:
            raise Pi05CompileError(
                f"this policy was compiled (mode {self.compile_mode!r}) with {compiled.attention} "
                f"attention; attention {self.attention!r} needs a new Pi05Policy"
            )

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: re-seed the noise generator (with `seed` if given, which then
        becomes the policy's seed) and clear lerobot's action queue."""
        self._check_attention()
        if seed is not None:
            self.seed = int(seed)
        self._generator = torch.Generator(device="cpu").manual_seed(self.seed)
        self.policy.reset()

    def next_noise(self) -> torch.Tensor:
        """The flow-matching start noise of the next chunk, (1, chunk_size, max_action_dim)
        float32, drawn on the CPU from the seeded generator (device-independent)."""
        shape = (1, self.config.chunk_size, self.config.max_action_dim)
        return torch.randn(shape, generator=self._generator, dtype=torch.float32)

    @torch.no_grad()
    def infer(self, observation: Observation, *, noise: torch.Tensor | None = None) -> ActionChunk:
        """One chunk of `chunk_length` actions (LIBERO action space, (H, 7)); `noise` overrides
        the generator's draw (which is then not advanced)."""
        self._check_attention()
        resolution = self.config.image_resolution[0]
        batch = self.preprocessor(observation_to_batch(observation, image_size=resolution))
        if noise is None:
            noise = self.next_noise()
        if self._compiled is not None:
            normalised, layer_inputs = self._compiled(batch, noise.to(self.device))
        else:
            self._captured, self._suffix_calls = {}, {}
            try:
                normalised = self.policy.predict_action_chunk(batch, noise=noise.to(self.device))
            finally:
                self._cast_mask = None
            layer_inputs = self._layer_inputs()
        actions = self.postprocessor(normalised)
        actions = actions[0].float().cpu()
        if self.clip:
            actions = actions.clamp(-1.0, 1.0)
        prefix_length = (
            next(iter(layer_inputs.values())).prefix_hidden.shape[1]
            if layer_inputs
            else self._prefix_length(batch)
        )
        return ActionChunk(
            actions=actions.numpy(),
            layer_inputs=layer_inputs,
            layout=self._layout(prefix_length),
        )

    def _prefix_length(self, batch) -> int:
        vision = self.model.paligemma.config.vision_config
        tokens = (vision.image_size // vision.patch_size) ** 2
        language = batch["observation.language.tokens"].shape[1]
        return tokens * len(self.config.image_features) + language

    @staticmethod
    def grid_to_upright(grid: np.ndarray) -> np.ndarray:
        """An attention grid of this policy's camera images, in the upright image's
        orientation (see `to_checkpoint_image`)."""
        return grid_to_upright(grid)

    def attention_reader(
        self, layer: int | None = None, head: int | None = None, camera: str = "agentview"
    ) -> Callable[[ActionChunk, str], np.ndarray]:
        """`(chunk, instruction) -> grid` of the expert's (layer, head), upright, recomputed
        from the chunk's hooked layer inputs (pi05_grid). Both are required: no unit has been
        selected for pi0.5 weights; `layer` must be one of `hooked_layers`."""
        if layer is None or head is None:
            raise ValueError(
                "pi0.5 needs an attention unit: give its expert layer and head "
                "(python -m knows_drake.run --attention-unit LAYER,HEAD)"
            )
        if layer not in self.hooked_layers:
            raise ValueError(f"layer {layer} is not hooked; the policy hooks {self.hooked_layers}")
        heads = self.model.gemma_expert.model.layers[layer].self_attn.config.num_attention_heads
        if not 0 <= head < heads:
            raise ValueError(f"no head {head}; the expert's layers have {heads}")
        if camera not in CAMERA_KEYS:
            raise ValueError(f"unknown camera {camera!r}; pi0.5 sees {sorted(CAMERA_KEYS)}")

        if self._compiled is None:

            def read_grid(chunk: ActionChunk, instruction: str) -> np.ndarray:
                return grid_to_upright(pi05_grid(self.model, chunk, layer, head, camera=camera))

            return read_grid
        layout = self._layout(self._warmup_prefix_length)
        extractor = CompiledGrid(
            self.model,
            layer,
            head,
            layout.vision[camera],
            layout.grid[camera],
            mode=self.compile_mode,
        )
        self.extraction_warmup_s[(layer, head, camera)] = extractor.warm_up(
            self._warmup_inputs[layer]
        )

        def read_compiled_grid(chunk: ActionChunk, instruction: str) -> np.ndarray:
            chunk_layout, inputs = _pi05_context(chunk, layer, camera)
            if tuple(chunk_layout.vision[camera]) != extractor.columns:
                raise Pi05CompileError(
                    f"the chunk's {camera} columns {chunk_layout.vision[camera]} are not the "
                    f"{extractor.columns} the extractor was compiled for"
                )
            grid = extractor(inputs).cpu().numpy().astype(np.float64)
            return grid_to_upright(grid)

        return read_compiled_grid


def time_inference(policy, observation: Observation, repeats: int = 10, warmup: int = 1) -> dict:
    """Wall-clock time of `policy.infer(observation)` (seconds): mean, median, min over
    `repeats` calls after `warmup` calls, CUDA synchronised."""

    def synchronise():
        if torch.cuda.is_available():
            torch.cuda.synchronize()

    for _ in range(warmup):
        policy.infer(observation)
    times = []
    for _ in range(repeats):
        synchronise()
        start = time.perf_counter()
        policy.infer(observation)
        synchronise()
        times.append(time.perf_counter() - start)
    return {
        "mean": float(np.mean(times)),
        "median": float(np.median(times)),
        "min": float(np.min(times)),
        "repeats": repeats,
    }


__all__ = [
    "AGENTVIEW_KEY",
    "CAMERA_KEYS",
    "IMAGE_SIZE",
    "PI05_COMPILE_MODES",
    "STATE_KEY",
    "TASK_KEY",
    "WRIST_KEY",
    "Pi05CompileError",
    "Pi05Policy",
    "Pi05WeightsError",
    "check_normalisation",
    "grid_to_upright",
    "load_pi05_weights",
    "load_processors",
    "observation_to_batch",
    "resolve_weights_file",
    "sdpa_mask",
    "time_inference",
    "to_checkpoint_image",
    "verify_weights",
]
