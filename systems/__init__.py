"""Drake LeafSystem adapters around the framework-free algorithms in knows_drake.

Timing, the same for every block of the 20 Hz loop: at tick t_k = k * 0.05 s the scene's outputs
describe the env after k steps, and its periodic discrete update at t_k steps the env with the
action it reads at t_k. Every other block's outputs are direct feedthrough from its inputs and
from the state stored at the previous tick, so a chain from the scene through policy, tracker,
target estimator and filter acts on the observation at t_k with no tick of lag; each block's
periodic update at t_k stores the result of that same evaluation. Drake applies unrestricted
updates before discrete ones at one instant, so the state that the scene's action depends on is
discrete (the expert's phase, the VLA's chunk, the filter's normals): all discrete updates read
the pre-update Context, and the scene steps with exactly the action shown at t_k. Blocks with
unrestricted updates (tracker, target estimator) keep their outputs idempotent instead: at a tick
whose result the state already holds they return it, so every reader sees the same value at t_k
before and after the update.
"""
