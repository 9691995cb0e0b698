"""The house VLA: a small attention-bearing vision-language-action model built like pi0.5 in
miniature, so that KNOWS can read a competent policy's attention without pi0.5.

Sequence: [agent-view patches | wrist patches | instruction tokens | proprioception] (the
prefix, attending to each other both ways) followed by H action queries (attending to the whole
prefix and to each other), decoded to H 7-D actions. Each layer is pre-norm (RMSNorm) attention
with grouped-query heads and rotary position embeddings at absolute sequence positions, then a
gated MLP; attention runs through PyTorch's fused scaled_dot_product_attention. The same
structure as pi0.5's Gemma layers is what lets one extraction routine serve both.

Language: a word vocabulary of our own, built from the instructions the model is trained on
(the 16 SafeLIBERO tasks have fixed LIBERO instruction strings), with an unknown-word token. It
needs no download and no large package; the cost is that unseen phrasings map to <unk>.

Grounding (config.grounding, off by default): the same layers also answer "where is <object>"
(HouseVla.locate). A grounding sample is the same prefix with the instruction's words replaced
by a query naming one object ("akita black bowl"), followed by one readout token per camera in
place of the action queries; each readout is decoded to the object's point, box and
visibility in its camera (knows_drake.policies.grounding's LABEL_FIELDS). Co-training on it
shapes the shared layers; the action path (forward) is the same computation with or without
it, and no loss touches attention weights.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from knows_drake.attention.extraction import extract_grid
from knows_drake.policies.interface import ActionChunk, Observation, TokenLayout

PAD, UNK = 0, 1
GROUNDING_CAMERAS = 2  # readout tokens: agent view, then wrist (grounding.CAMERAS)
GROUNDING_OUTPUTS = 7  # per camera: u, v, u_min, v_min, u_max, v_max, in-view logit


@dataclass
class HouseVlaConfig:
    image_size: int = 128
    agentview_patch: int = 8  # 16 x 16 agent-view grid at 128 px
    wrist_patch: int = 16  # 8 x 8 wrist grid
    width: int = 128
    layers: int = 4
    heads: int = 4
    kv_heads: int = 1  # grouped-query attention, as pi0.5 (8 query heads : 1 KV head)
    mlp_ratio: int = 4
    max_words: int = 16
    chunk: int = 8  # H action queries
    rope_theta: float = 10000.0
    vocabulary: list[str] = field(default_factory=list)  # index 0: <pad>, 1: <unk>
    # The (layer, head) KNOWS reads, written by head selection (None: not selected yet).
    attention_layer: int | None = None
    attention_head: int | None = None
    # How the 8-D LIBERO state's orientation (axis-angle) reaches the model: "axis_angle" as is,
    # or "rotation_6d", the first two columns of its rotation matrix. A gripper pointing down
    # is a rotation of about pi, where a small turn makes the axis-angle vector jump to its
    # antipode; the rotation matrix stays continuous (see encode_state).
    state_encoding: str = "axis_angle"
    # Whether the model has the grounding readout (HouseVla.locate); off: the weights and the
    # actions are those of a model without it.
    grounding: bool = False

    def __post_init__(self):
        if self.width % self.heads or self.heads % self.kv_heads:
            raise ValueError("width must divide into heads, and heads into kv_heads groups")
        if self.state_encoding not in STATE_ENCODINGS:
            raise ValueError(
                f"state_encoding must be one of {sorted(STATE_ENCODINGS)}, "
                f"got {self.state_encoding!r}"
            )
        for patch in (self.agentview_patch, self.wrist_patch):
            if self.image_size % patch:
                raise ValueError(f"image_size {self.image_size} is not a multiple of {patch}")

    @classmethod
    def for_image_size(cls, image_size: int, **fields) -> HouseVlaConfig:
        """The default token grids (16 x 16 agent view, 8 x 8 wrist) at `image_size` px;
        `fields` override any of them."""
        return cls(
            **{
                "image_size": image_size,
                "agentview_patch": max(1, image_size // 16),
                "wrist_patch": max(1, image_size // 8),
                **fields,
            }
        )

    @property
    def head_dim(self) -> int:
        return self.width // self.heads

    def grid(self, camera: str) -> int:
        patch = self.agentview_patch if camera == "agentview" else self.wrist_patch
        return self.image_size // patch

    @property
    def prefix_length(self) -> int:
        return self.grid("agentview") ** 2 + self.grid("wrist") ** 2 + self.max_words + 1


STATE_ENCODINGS = {"axis_angle": 8, "rotation_6d": 11}  # -> features per state


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrices (Rodrigues; exact near zero too)."""
    angle = rotvec.norm(dim=-1, keepdim=True)[..., None]  # (..., 1, 1)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*rotvec.shape[:-1], 3, 3)
    small = angle < 1e-6
    safe = torch.where(small, torch.ones_like(angle), angle)
    a = torch.where(small, 1.0 - angle**2 / 6.0, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - angle**2 / 24.0, (1.0 - torch.cos(safe)) / safe**2)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def encode_state(state: torch.Tensor, encoding: str) -> torch.Tensor:
    """(B, 8) LIBERO state [p_WE, axis-angle of R_WE, 2 finger positions] -> the model's state
    features: unchanged for "axis_angle"; [p_WE, R_WE[:, 0], R_WE[:, 1], fingers] (11) for
    "rotation_6d", which is continuous in the gripper's orientation."""
    if encoding == "axis_angle":
        return state
    R = axis_angle_to_matrix(state[:, 3:6])
    return torch.cat([state[:, :3], R[..., 0], R[..., 1], state[:, 6:]], -1)


def words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


def build_vocabulary(instructions) -> list[str]:
    """<pad>, <unk>, then every word of the instructions in first-seen order."""
    vocabulary = ["<pad>", "<unk>"]
    for instruction in instructions:
        for word in words(instruction):
            if word not in vocabulary:
                vocabulary.append(word)
    return vocabulary


class RMSNorm(nn.Module):
    def __init__(self, width: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(width))
        self.eps = eps

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


def rope(x: torch.Tensor, positions: torch.Tensor, theta: float) -> torch.Tensor:
    """Rotary embedding of (B, heads, L, d) at absolute positions (L,), half-split pairing as in
    HF Gemma (rotate_half)."""
    d = x.shape[-1]
    frequencies = theta ** (-torch.arange(0, d, 2, device=x.device, dtype=torch.float32) / d)
    angles = positions.to(torch.float32)[:, None] * frequencies[None, :]  # (L, d/2)
    cos = torch.cat([angles.cos(), angles.cos()], -1).to(x.dtype)
    sin = torch.cat([angles.sin(), angles.sin()], -1).to(x.dtype)
    first, second = x[..., : d // 2], x[..., d // 2 :]
    return x * cos + torch.cat([-second, first], -1) * sin


class Attention(nn.Module):
    def __init__(self, config: HouseVlaConfig):
        super().__init__()
        self.config = config
        d, h, kv = config.head_dim, config.heads, config.kv_heads
        self.q_proj = nn.Linear(config.width, h * d, bias=False)
        self.k_proj = nn.Linear(config.width, kv * d, bias=False)
        self.v_proj = nn.Linear(config.width, kv * d, bias=False)
        self.o_proj = nn.Linear(h * d, config.width, bias=False)

    def queries_keys(self, x, positions):
        """Rotated queries (B, heads, L, d) and keys (B, kv_heads, L, d) of normed input x."""
        b, length, _ = x.shape
        d, theta = self.config.head_dim, self.config.rope_theta
        q = self.q_proj(x).view(b, length, self.config.heads, d).transpose(1, 2)
        k = self.k_proj(x).view(b, length, self.config.kv_heads, d).transpose(1, 2)
        return rope(q, positions, theta), rope(k, positions, theta)

    def forward(self, x, positions, mask):
        b, length, _ = x.shape
        q, k = self.queries_keys(x, positions)
        v = self.v_proj(x).view(b, length, self.config.kv_heads, self.config.head_dim)
        v = v.transpose(1, 2)
        groups = self.config.heads // self.config.kv_heads
        out = functional.scaled_dot_product_attention(
            q, k.repeat_interleave(groups, 1), v.repeat_interleave(groups, 1), attn_mask=mask
        )
        return self.o_proj(out.transpose(1, 2).reshape(b, length, -1))


class Layer(nn.Module):
    def __init__(self, config: HouseVlaConfig):
        super().__init__()
        self.input_norm = RMSNorm(config.width)
        self.attention = Attention(config)
        self.mlp_norm = RMSNorm(config.width)
        hidden = config.mlp_ratio * config.width
        self.gate = nn.Linear(config.width, hidden, bias=False)
        self.up = nn.Linear(config.width, hidden, bias=False)
        self.down = nn.Linear(hidden, config.width, bias=False)

    def forward(self, x, positions, mask):
        x = x + self.attention(self.input_norm(x), positions, mask)
        y = self.mlp_norm(x)
        return x + self.down(functional.gelu(self.gate(y), approximate="tanh") * self.up(y))


class HouseVla(nn.Module):
    """images (B, 3, H, W) float in [0, 1], word ids (B, max_words), state (B, 8) -> (B, H, 7)."""

    def __init__(self, config: HouseVlaConfig):
        super().__init__()
        self.config = config
        w = config.width
        self.agentview_patches = nn.Conv2d(3, w, config.agentview_patch, config.agentview_patch)
        self.wrist_patches = nn.Conv2d(3, w, config.wrist_patch, config.wrist_patch)
        self.camera_embedding = nn.Parameter(torch.zeros(2, w))
        self.word_embedding = nn.Embedding(max(len(config.vocabulary), 2), w, padding_idx=PAD)
        self.state_projection = nn.Linear(STATE_ENCODINGS[config.state_encoding], w)
        self.action_queries = nn.Parameter(torch.randn(config.chunk, w) * 0.02)
        self.layers = nn.ModuleList(Layer(config) for _ in range(config.layers))
        self.final_norm = RMSNorm(w)
        self.action_head = nn.Linear(w, 7)
        if config.grounding:  # created after the action path's weights: its init is unchanged
            self.grounding_queries = nn.Parameter(torch.randn(GROUNDING_CAMERAS, w) * 0.02)
            self.grounding_head = nn.Linear(w, GROUNDING_OUTPUTS)

    def tokenize(self, instructions) -> torch.Tensor:
        index = {word: i for i, word in enumerate(self.config.vocabulary)}
        ids = torch.full((len(instructions), self.config.max_words), PAD, dtype=torch.long)
        for row, text in enumerate(instructions):
            tokens = [index.get(w, UNK) for w in words(text)][: self.config.max_words]
            ids[row, : len(tokens)] = torch.tensor(tokens, dtype=torch.long)
        return ids

    def query_ids(self, queries) -> torch.Tensor:
        """Word ids of grounding queries (object names); ValueError for a query with a word the
        vocabulary lacks (an object the model was not trained to find)."""
        known = set(self.config.vocabulary)
        for query in queries:
            unknown = [w for w in words(query) if w not in known]
            if unknown or not words(query):
                raise ValueError(
                    f"cannot ground {query!r}: the model knows no object by the words "
                    f"{unknown or [query]}"
                )
        return self.tokenize(queries)

    def attention_mask(self, word_ids: torch.Tensor, queries: int | None = None) -> torch.Tensor:
        """(B, 1, L, L) bool, True = may attend: the prefix attends to the prefix (minus padded
        words); the `queries` tokens after it (default: the H action queries) attend to the
        prefix (minus padding) and to every query."""
        b = word_ids.shape[0]
        queries = self.config.chunk if queries is None else queries
        length = self.config.prefix_length + queries
        keys = torch.ones(b, length, dtype=torch.bool, device=word_ids.device)
        start = self.config.grid("agentview") ** 2 + self.config.grid("wrist") ** 2
        keys[:, start : start + self.config.max_words] = word_ids != PAD
        mask = keys[:, None, None, :].expand(b, 1, length, length).clone()
        prefix = self.config.prefix_length
        mask[:, :, :prefix, prefix:] = False  # the prefix never sees the queries
        return mask

    def _readout(self, agentview, wrist, word_ids, state, queries: torch.Tensor, layers=()):
        """(the final-normed outputs (B, Q, width) of the `queries` (Q, width) tokens after the
        prefix of these images, words and state; the inputs of `layers` in that order)."""
        b = agentview.shape[0]
        a = self.agentview_patches(agentview).flatten(2).transpose(1, 2) + self.camera_embedding[0]
        v = self.wrist_patches(wrist).flatten(2).transpose(1, 2) + self.camera_embedding[1]
        tokens = torch.cat(
            [
                a,
                v,
                self.word_embedding(word_ids),
                self.state_projection(encode_state(state, self.config.state_encoding))[:, None],
                queries[None].expand(b, -1, -1),
            ],
            1,
        )
        positions = torch.arange(tokens.shape[1], device=tokens.device)
        mask = self.attention_mask(word_ids, len(queries))
        kept = {}
        for index, layer in enumerate(self.layers):
            if index in layers:
                kept[index] = tokens
            tokens = layer(tokens, positions, mask)
        outputs = self.final_norm(tokens[:, self.config.prefix_length :])
        return outputs, tuple(kept[index] for index in layers)

    def forward(self, agentview, wrist, word_ids, state):
        return self.forward_with_layer_inputs(agentview, wrist, word_ids, state, ())[0]

    def forward_with_layer_inputs(self, agentview, wrist, word_ids, state, layers):
        """(actions, the inputs of `layers` in that order): what forward pre-hooks on those
        layers would keep, as outputs (for compiled and captured calls, where hooks cannot
        reach)."""
        queries, kept = self._readout(
            agentview, wrist, word_ids, state, self.action_queries, layers
        )
        return self.action_head(queries), kept

    def locate(self, agentview, wrist, query_ids, state):
        """Where the objects named by `query_ids` (B, max_words; query_ids()) are: (B, 2, 7),
        per camera (agent view, wrist) [u, v, u_min, v_min, u_max, v_max] in normalised image
        coordinates and the logit of the object being in view."""
        if not self.config.grounding:
            raise ValueError("this model has no grounding readout (config.grounding is off)")
        readout, _ = self._readout(agentview, wrist, query_ids, state, self.grounding_queries)
        return self.grounding_head(readout)


# ------------------------------------------------------------------ checkpoints

WEIGHTS, CONFIG = "model.safetensors", "config.json"


def save_checkpoint(model: HouseVla, directory, **metadata) -> Path:
    """safetensors weights + config.json (the config and `metadata`, e.g. the dataset's
    fingerprint and the command that trained it)."""
    from safetensors.torch import save_file

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, directory / WEIGHTS)
    record = {"config": dataclasses.asdict(model.config), "metadata": metadata}
    (directory / CONFIG).write_text(json.dumps(record, indent=1))
    return directory


def load_checkpoint(directory, expected: HouseVlaConfig | None = None) -> tuple[HouseVla, dict]:
    """(model in eval mode, metadata). Refuses (ValueError) a checkpoint whose config differs
    from `expected`, or whose weights do not match its own config exactly."""
    from safetensors.torch import load_file

    directory = Path(directory)
    if not (directory / WEIGHTS).is_file() or not (directory / CONFIG).is_file():
        raise ValueError(f"{directory} is not a house-VLA checkpoint ({WEIGHTS} + {CONFIG})")
    record = json.loads((directory / CONFIG).read_text())
    config = HouseVlaConfig(**record["config"])
    if expected is not None and dataclasses.asdict(expected) != dataclasses.asdict(config):
        differing = [
            k for k, v in dataclasses.asdict(expected).items() if record["config"].get(k) != v
        ]
        raise ValueError(f"checkpoint {directory} has a different config: {differing}")
    model = HouseVla(config)
    try:
        missing, unexpected = model.load_state_dict(load_file(directory / WEIGHTS), strict=False)
    except RuntimeError as error:  # a tensor of the wrong shape
        raise ValueError(f"checkpoint {directory} does not match its config: {error}") from None
    if missing or unexpected:
        raise ValueError(
            f"checkpoint {directory} does not match its config: missing {missing}, "
            f"unexpected {unexpected}"
        )
    return model.eval(), record.get("metadata", {})


# Config fields that fix the shapes and meaning of the weights; a warm start needs them equal.
ARCHITECTURE_FIELDS = (
    "image_size", "agentview_patch", "wrist_patch", "width", "layers", "heads", "kv_heads",
    "mlp_ratio", "max_words", "chunk", "rope_theta",
)  # fmt: skip


def warm_start(model: HouseVla, directory) -> list[str]:
    """Copies a trained checkpoint's weights into `model` (fine-tuning) and returns the names of
    the tensors that were adapted rather than copied. The architecture must match
    (ValueError otherwise); the vocabulary and the state encoding may differ:
    - word embeddings are copied row by row for the words both vocabularies share (new words
      keep their fresh initialisation);
    - from "axis_angle" to "rotation_6d" the state projection keeps its position, finger and
      bias weights, and its six rotation-matrix columns start at zero, so the warm-started model
      first ignores the orientation (whose axis-angle sign flips it should not have read);
    - a grounding readout (config.grounding) that the source lacks starts fresh; one that the
      source has and `model` lacks is left out."""
    from safetensors.torch import load_file

    directory = Path(directory)
    if not (directory / WEIGHTS).is_file() or not (directory / CONFIG).is_file():
        raise ValueError(f"{directory} is not a house-VLA checkpoint ({WEIGHTS} + {CONFIG})")
    source = HouseVlaConfig(**json.loads((directory / CONFIG).read_text())["config"])
    differing = [f for f in ARCHITECTURE_FIELDS if getattr(source, f) != getattr(model.config, f)]
    if differing:
        raise ValueError(
            f"cannot warm-start from {directory}: its architecture differs in {differing}"
        )
    weights = load_file(directory / WEIGHTS)
    state = model.state_dict()
    adapted = []
    with torch.no_grad():
        for name, tensor in state.items():
            if name not in weights and name.startswith("grounding_"):
                adapted.append(name)  # a grounding readout the source lacks: fresh
            elif name == "word_embedding.weight":
                rows = {w: i for i, w in enumerate(source.vocabulary)}
                for i, word in enumerate(model.config.vocabulary):
                    if word in rows:
                        tensor[i] = weights[name][rows[word]]
                if model.config.vocabulary != source.vocabulary:
                    adapted.append(name)
            elif name == "state_projection.weight" and tensor.shape != weights[name].shape:
                if (source.state_encoding, model.config.state_encoding) != (
                    "axis_angle", "rotation_6d",
                ):  # fmt: skip
                    raise ValueError(
                        f"cannot warm-start a {model.config.state_encoding} state projection "
                        f"from {source.state_encoding}"
                    )
                tensor.zero_()
                tensor[:, :3] = weights[name][:, :3]  # position
                tensor[:, 9:] = weights[name][:, 6:]  # fingers
                adapted.append(name)
            else:
                tensor.copy_(weights[name])
    return adapted


# ------------------------------------------------------------------ the policy interface


class HouseVlaPolicy:
    """The Policy interface over a HouseVla: observations in, ActionChunks out.

    `hooked_layers` are the layers whose inputs each chunk carries (forward pre-hooks; the
    forward pass itself is unchanged). Deterministic: eval mode, no sampling.

    `compile_mode` (COMPILE_MODES; "none": the eager forward with hooks) runs each chunk as one
    static function (knows_drake.policies.house_vla_compiled) under torch.compile or recorded
    into one CUDA graph ("cudagraphs", CUDA only), warmed up here at the model's shapes; the
    hooked layers' inputs are then outputs of that function, and `attention_reader` captures
    its one-head grid the same way. A call the capture cannot serve is refused with
    CompiledCallError.
    """

    def __init__(
        self,
        model: HouseVla,
        *,
        hooked_layers=(),
        device="cpu",
        dtype=torch.float32,
        compile_mode: str = "none",
    ):
        from knows_drake.policies.compiled_calls import COMPILE_MODES, STATIC_MODES

        if compile_mode not in ("none", *STATIC_MODES):  # "uncompiled": the static function as is
            raise ValueError(f"compile_mode must be one of {COMPILE_MODES}, got {compile_mode!r}")
        self.model = model.to(device=device, dtype=dtype).eval()
        self.device, self.dtype = torch.device(device), dtype
        config = model.config
        self.chunk_length = config.chunk
        agentview, wrist = config.grid("agentview") ** 2, config.grid("wrist") ** 2
        self.layout = TokenLayout(
            vision={"agentview": (0, agentview), "wrist": (agentview, agentview + wrist)},
            grid={camera: (config.grid(camera),) * 2 for camera in ("agentview", "wrist")},
            action_queries=(config.prefix_length, config.prefix_length + config.chunk),
        )
        self._captured: dict[int, torch.Tensor] = {}
        self.hooked_layers = tuple(int(index) for index in hooked_layers)
        for index in self.hooked_layers:
            if not 0 <= index < len(model.layers):
                raise ValueError(f"no layer {index}; the model has {len(model.layers)}")
        self.compile_mode = compile_mode
        self.warmup_s: float | None = None
        self.extraction_warmup_s: dict[tuple[int, int, str], float] = {}
        self._compiled = None
        if compile_mode == "none":
            for index in self.hooked_layers:
                model.layers[index].register_forward_pre_hook(self._capture(index))
        else:
            self._warm_up()

    def _capture(self, index):
        def hook(module, args):
            self._captured[index] = args[0].detach()

        return hook

    @torch.inference_mode()
    def _warm_up(self) -> None:
        """Compile / capture the chunk at the shapes every observation has (two images of the
        model's size, the padded word ids, the state), from a blank observation."""
        from knows_drake.policies.house_vla_compiled import HouseChunk

        size = self.model.config.image_size
        blank = np.zeros((size, size, 3), np.uint8)
        compiled = HouseChunk(self.model, mode=self.compile_mode, hooked_layers=self.hooked_layers)
        self._warmup_inputs = self._inputs(Observation(blank, blank, np.zeros(8), "warm up"))
        self.warmup_s = compiled.warm_up(self._warmup_inputs)
        self._compiled = compiled

    @property
    def compile_report(self) -> dict:
        """The compile mode and the warm-up seconds of the chunk and of each (layer, head,
        camera) extractor made so far."""
        return {
            "compile_mode": self.compile_mode,
            "warmup_s": self.warmup_s,
            "extraction_warmup_s": {
                f"{layer},{head},{camera}": seconds
                for (layer, head, camera), seconds in self.extraction_warmup_s.items()
            },
        }

    def reset(self) -> None:
        self._captured.clear()

    def _images(self, rgb) -> torch.Tensor:
        size = self.model.config.image_size
        image = torch.tensor(rgb, device=self.device).permute(2, 0, 1)[None].to(self.dtype)
        if image.shape[-2:] != (size, size):
            raise ValueError(f"images must be {size} x {size}, got {tuple(image.shape[-2:])}")
        return image / 255.0

    def _inputs(self, observation) -> tuple[torch.Tensor, ...]:
        return (
            self._images(observation.agentview_rgb),
            self._images(observation.wrist_rgb),
            self.model.tokenize([observation.instruction]).to(self.device),
            torch.as_tensor(observation.state, device=self.device, dtype=self.dtype)[None],
        )

    @torch.inference_mode()
    def infer(self, observation):
        inputs = self._inputs(observation)
        if self._compiled is None:
            self._captured = {}
            actions = self.model(*inputs)
            layer_inputs = dict(self._captured)
        else:
            actions, layer_inputs = self._compiled(inputs)
        return ActionChunk(
            actions=actions[0].clamp(-1.0, 1.0).float().cpu().numpy(),
            layer_inputs=layer_inputs,
            layout=self.layout,
        )

    def attention_reader(
        self, layer: int | None = None, head: int | None = None, camera: str = "agentview"
    ) -> Callable[[ActionChunk, str], np.ndarray]:
        """`(chunk, instruction) -> grid` of query head `head` of `layer` (defaults: the unit
        head selection wrote into the checkpoint's config), recomputed from the chunk's hooked
        input of that layer (extract_grid; compiled policies: the same, captured); the grid is
        in the upright image's orientation."""
        config = self.model.config
        layer = config.attention_layer if layer is None else layer
        head = config.attention_head if head is None else head
        if layer is None or head is None:
            raise ValueError(
                "no attention unit: give layer and head, or run head selection on the checkpoint"
            )
        if layer not in self.hooked_layers:
            raise ValueError(
                f"layer {layer} is not hooked; the policy hooks {self.hooked_layers} "
                f"(build it with hooked_layers=({layer},))"
            )
        if not 0 <= head < config.heads:
            raise ValueError(f"no head {head}; the model's layers have {config.heads}")
        if camera not in self.layout.vision:
            raise ValueError(
                f"unknown camera {camera!r}; the model sees {sorted(self.layout.vision)}"
            )
        model = self.model
        if self._compiled is None:

            def read_grid(chunk, instruction: str):
                return extract_grid(model, chunk, instruction, layer, head, camera=camera)

            return read_grid
        from knows_drake.policies.house_vla_compiled import HouseGrid

        extractor = HouseGrid(model, layer, head, camera, mode=self.compile_mode)
        _, warmup_layer_inputs = self._compiled(self._warmup_inputs)
        self.extraction_warmup_s[(layer, head, camera)] = extractor.warm_up(
            warmup_layer_inputs[layer], self._warmup_inputs[2]
        )

        def read_compiled_grid(chunk, instruction: str):
            layout = chunk.layout
            if layout is None or (layout.action_queries, layout.vision[camera]) != (
                extractor.queries,
                extractor.columns,
            ):
                raise ValueError(f"the chunk's layout {layout} is not this model's")
            if layer not in chunk.layer_inputs:
                raise ValueError(
                    f"layer {layer} was not hooked (hooked: {sorted(chunk.layer_inputs)})"
                )
            with torch.inference_mode():  # as at warm-up (the graph's guards tell them apart)
                word_ids = model.tokenize([instruction]).to(self.device)
                grid = extractor(chunk.layer_inputs[layer], word_ids)
            return grid.cpu().numpy().astype(np.float64)

        return read_compiled_grid


# ------------------------------------------------------------------ the shipped checkpoint

SHIPPED_CHECKPOINT = Path(__file__).parent / "checkpoints" / "house_vla"


def load_house_policy(
    checkpoint=None, *, hooked_layers=(), device="cpu", dtype=torch.float32, compile_mode="none"
) -> HouseVlaPolicy:
    """A HouseVlaPolicy from `checkpoint` (a folder; default: the one shipped in the package);
    `hooked_layers="all"` hooks every layer; `compile_mode` as HouseVlaPolicy's."""
    directory = Path(checkpoint) if checkpoint is not None else SHIPPED_CHECKPOINT
    model, metadata = load_checkpoint(directory)
    if hooked_layers == "all":
        hooked_layers = range(model.config.layers)
    policy = HouseVlaPolicy(
        model, hooked_layers=hooked_layers, device=device, dtype=dtype, compile_mode=compile_mode
    )
    policy.metadata = metadata
    return policy
