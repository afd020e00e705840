"""TaskConfig.grasp_capture: how forgiving a lace grasp is."""
import numpy as np
import pytest

from bytemini import ShoeLacingEnv, TaskConfig
from bytemini.teleop import ScriptedTeleoperator, TeleopNoise


class _HighPick(ScriptedTeleoperator):
    """Picks the end with the pinch point 2 cm above where it should be, once."""

    def _grasp_point(self, e):
        p, yaw = super()._grasp_point(e)
        return p + np.array([0.0, 0.0, 0.02]), yaw

    def _script(self):
        e = self.sim.target_end
        self._pick(e if self.sim.layout.get("crossed_ends") is None else 1 - e, e)


@pytest.mark.parametrize("native", [True, False])
@pytest.mark.parametrize("capture, picked", [(0.0, False), (0.01, False), (0.025, True)])
def test_closed_jaws_above_the_lace_take_it_only_within_the_capture_distance(capture, picked, native):
    env = ShoeLacingEnv(config=TaskConfig(difficulty=0.0, grasp_capture=capture))
    if native and not env.sim.use_native:
        pytest.skip("no native tick here (no C compiler)")
    env.sim.use_native = native  # the compiled loop's grasp fast path must hand capture cases back
    op = _HighPick(noise=TeleopNoise.clean(), seed=3, max_attempts=1)
    td, meta = op.run(env, seed=3)
    # the pinch point closes ~2.3 cm above the lace's centre line: the jaws shut
    # in the air; only a capture distance beyond that (+ the lace radius) takes it
    assert meta["stage_reached"]["picked"] is picked


def test_grasp_capture_is_validated():
    with pytest.raises(ValueError, match="grasp_capture"):
        TaskConfig(grasp_capture=-0.01)
    with pytest.raises(ValueError, match="grasp_capture"):
        TaskConfig(grasp_capture=0.1)
