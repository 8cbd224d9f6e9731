"""Camera: render the view of each simulator state with pybullet, apply the scenario's
perturbations and publish it; answer queries for the reference image at the desired pose.

Noise is drawn from a generator seeded with (scenario seed, tick), so a frame's image does not
depend on which frames were rendered before it — lockstep runs repeat bit for bit, also across
a restart of this process (``shared.sim.camera.FrameNoise`` draws the next frame's ahead).
"""

from __future__ import annotations

from vservo.shared.geometry.lens import Lens
from vservo.shared.messages import Image
from vservo.shared.runtime import Service, service_main
from vservo.shared.sim.camera import FrameNoise, perturb
from vservo.shared.sim.scene import Scene


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    keys = svc.bus.keys
    shape = (sc.camera.height, sc.camera.width, 3)
    lens = Lens.of_config(sc.camera).fields()  # what the calibration says; the scene's is real
    with Scene(sc) as scene, FrameNoise(sc.seed, sc.perturbations, shape) as noise:
        desired, pixels, ms = scene.render_goal()
        reference = Image(seq=0, stamp=0.0, pose=desired, pixels=pixels, render_ms=ms, **lens)
        encoded = reference.encode()
        if not sc.features.reference_image:  # else the features service serves that file
            svc.bus.queryable(keys.reference, lambda: encoded)
        svc.log.info("rendering with the %s renderer", scene.renderer)
        states = svc.inbox(depth=1)
        image_pub = svc.bus.publisher(keys.image, latest=True)
        svc.ready()
        for state in svc.each(states):
            rgb, render_ms = scene.render_state(state.pose, state.joints)
            rgb = perturb(rgb, sc.perturbations, noise.take(state.seq))
            image_pub.put(
                Image(
                    seq=state.seq,
                    stamp=state.stamp,
                    pose=state.pose,
                    pixels=rgb,
                    render_ms=render_ms,
                    **lens,
                ).for_bus(sc.camera.encoding, sc.camera.jpeg_quality)
            )
            svc.seq = state.seq
            svc.counters["published"] += 1


if __name__ == "__main__":
    service_main("camera", loop)
