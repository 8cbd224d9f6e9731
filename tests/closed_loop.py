"""A lockstep servo loop in one process, for the library tests: the simulated robot, the real
pybullet render through the scenario's lens, the features pipeline and the controller's
session, frame by frame — what the services do, without the bus (the stack tests run that)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from vservo.shared.config import Scenario
from vservo.shared.control.servo import Frame
from vservo.shared.control.session import Decision, ServoSession
from vservo.shared.geometry.lens import Lens
from vservo.shared.sim.camera import FrameNoise, perturb
from vservo.shared.sim.robot import make_robot
from vservo.shared.sim.scene import Scene
from vservo.shared.vision.pipeline import FeaturePipeline


@dataclass
class Loop:
    """What a run did: the true ``poses`` before each frame's command, each frame's
    ``decisions`` and the ``commands`` sent (None where none went out)."""

    session: ServoSession
    poses: list[np.ndarray] = field(default_factory=list)
    decisions: list[Decision] = field(default_factory=list)

    @property
    def last(self) -> Decision:
        return self.decisions[-1]

    @property
    def commands(self) -> list[np.ndarray | None]:
        return [d.command for d in self.decisions]


def drive(
    sc: Scenario,
    frames: int,
    *,
    until: Callable[[Decision], bool] = lambda d: d.output.converged,
    on_frame: Callable[[int, ServoSession], None] | None = None,
) -> Loop:
    """Run ``sc`` in lockstep for at most ``frames`` frames, or until ``until`` says (by
    default: converged), or until the session holds the robot still for good (stopped, or
    paused with nothing to send). ``on_frame(k, session)`` before frame k is processed (a
    request, as the bus would bring it)."""
    robot = make_robot(sc)
    lens = Lens.of_config(sc.camera)
    model = sc.robot.command_model
    shape = (sc.camera.height, sc.camera.width, 3)
    with Scene(sc) as scene, FrameNoise(sc.seed, sc.perturbations, shape) as noise:
        goal = scene.render_goal()[1]
        pipeline = FeaturePipeline(sc.features, goal)
        loop = Loop(ServoSession(sc))
        dt = sc.run.dt_s
        for k in range(frames):
            if on_frame is not None:
                on_frame(k, loop.session)
            joints = robot.reading()["joints"]
            rendered = scene.render_state(robot.pose, joints)[0]
            rgb = perturb(rendered, sc.perturbations, noise.take(k))  # as the camera does
            fm = pipeline.process(rgb, lens)
            d = loop.session.step(
                Frame(k, k * dt, fm.desired_xy, fm.current_xy, fm.inlier, fm.H, lens)
            )
            loop.poses.append(robot.pose.copy())
            loop.decisions.append(d)
            if until(d) or (d.command is None and on_frame is None):
                break
            if d.command is not None:
                robot.step(robot.twist_for(model, d.command), dt)
    return loop
