"""The antipodal axis-angle used by benchmarks/studies/state_representation.py is the same
rotation."""

import numpy as np
from scipy.spatial.transform import Rotation

from knows_drake.evaluation.studies import AntipodalState, antipode


def test_the_antipode_is_the_same_rotation_written_the_other_way():
    for rotvec in ([-1.94, -2.46, 0.04], [0.3, -0.2, 0.1], [0.0, 0.0, 3.1]):
        other = antipode(rotvec)
        assert np.linalg.norm(other - rotvec) > 0.1
        np.testing.assert_allclose(
            Rotation.from_rotvec(other).as_matrix(), Rotation.from_rotvec(rotvec).as_matrix(),
            atol=1e-12,
        )  # fmt: skip
    np.testing.assert_array_equal(antipode(np.zeros(3)), np.zeros(3))


def test_the_wrapper_changes_only_the_orientation_it_passes_on():
    from knows_drake.policies.interface import Observation

    class Recorder:
        chunk_length = 8

        def infer(self, observation):
            self.seen = observation
            return "chunk"

    recorder = Recorder()
    wrapped = AntipodalState(recorder)
    state = np.array([0.1, 0.2, 0.3, -1.94, -2.46, 0.04, 0.04, -0.04])
    image = np.zeros((8, 8, 3), np.uint8)
    observation = Observation(image, image, state, "go")
    assert wrapped.infer(observation) == "chunk"
    assert wrapped.chunk_length == 8
    kept = [0, 1, 2, 6, 7]
    np.testing.assert_array_equal(recorder.seen.state[kept], observation.state[kept])
    np.testing.assert_allclose(recorder.seen.state[3:6], antipode(state[3:6]), rtol=1e-6)
