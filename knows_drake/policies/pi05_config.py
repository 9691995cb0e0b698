"""What a LIBERO pi0.5 checkpoint expects, without importing torch or lerobot: its feature
keys, its image size and the attention kernels Pi05Policy can run (for command-line choices)."""

AGENTVIEW_KEY = "observation.images.image"
WRIST_KEY = "observation.images.image2"
STATE_KEY = "observation.state"
TASK_KEY = "task"
CAMERA_KEYS = {"agentview": AGENTVIEW_KEY, "wrist": WRIST_KEY}
IMAGE_SIZE = 224
WEIGHTS_FILE = "model.safetensors"
# Pi05Policy.attention: fused SDPA (the default) or lerobot's eager attention.
PI05_ATTENTION_KERNELS = ("sdpa", "eager")

__all__ = [
    "AGENTVIEW_KEY",
    "CAMERA_KEYS",
    "IMAGE_SIZE",
    "PI05_ATTENTION_KERNELS",
    "STATE_KEY",
    "TASK_KEY",
    "WEIGHTS_FILE",
    "WRIST_KEY",
]
