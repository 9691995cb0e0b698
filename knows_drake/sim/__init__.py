"""The LIBERO/MuJoCo scene: offline set-up and a framework-free wrapper (co-simulated by knows_drake.systems)."""
