"""The LIBERO/MuJoCo scene: offline set-up and a framework-free scene wrapper."""
