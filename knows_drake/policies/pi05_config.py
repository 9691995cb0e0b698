"""What a LIBERO pi0.5 checkpoint expects, without importing torch or lerobot: its feature
keys, its image size, the attention kernels and the compile modes Pi05Policy can run (for
command-line choices)."""

AGENTVIEW_KEY = "observation.images.image"
WRIST_KEY = "observation.images.image2"
STATE_KEY = "observation.state"
TASK_KEY = "task"
CAMERA_KEYS = {"agentview": AGENTVIEW_KEY, "wrist": WRIST_KEY}
IMAGE_SIZE = 224
WEIGHTS_FILE = "model.safetensors"
# Pi05Policy.attention: fused SDPA (the default) or lerobot's eager attention.
PI05_ATTENTION_KERNELS = ("sdpa", "eager")
# Pi05Policy.compile_mode: "none" runs lerobot's eager path (hooks, ~10,000 kernel launches per
# chunk); the others run the chunk as one static function (policies/pi05_compiled.py) under
# torch.compile ("default", "reduce-overhead", "max-autotune") or recorded into one CUDA graph
# without a compiler ("cudagraphs", CUDA only).
PI05_COMPILE_MODES = ("none", "default", "reduce-overhead", "max-autotune", "cudagraphs")

__all__ = [
    "AGENTVIEW_KEY",
    "CAMERA_KEYS",
    "IMAGE_SIZE",
    "PI05_ATTENTION_KERNELS",
    "PI05_COMPILE_MODES",
    "STATE_KEY",
    "TASK_KEY",
    "WEIGHTS_FILE",
    "WRIST_KEY",
]
