"""ROS 2 bridge, in: a ROS 2 camera's ``image_raw`` and ``camera_info`` in place of the
simulated camera. The camera — K, the image size and the lens distortion — is the first
camera_info's (``camera.intrinsics = "camera_info"``, the default) or ``[camera]``'s, which
every camera_info must then agree with (``shared.ros2.convert.CameraInfoGate``). Images go on
as vservo images, numbered from 0, with that camera, while the latest camera_info agrees; a
camera_info that disagrees or changes holds them back, counted, and says why in the status:
the robot holds still (no command comes)."""

from __future__ import annotations

from vservo.shared.geometry.lens import Lens
from vservo.shared.messages import Image
from vservo.shared.ros2 import convert
from vservo.shared.ros2.node import Input, Ros2Node
from vservo.shared.ros2.wire import CAMERA_INFO, IMAGE, SENSOR_QOS
from vservo.shared.runtime import Service, service_main


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    cfg, cam = sc.ros2, sc.camera
    node = Ros2Node.of(svc.join(cfg.router), cfg, f"{cfg.node_name}_camera")
    gate = convert.CameraInfoGate(None if cam.from_camera_info else Lens.of_config(cam))
    inbox = node.subscribe(
        {
            cfg.image: Input(IMAGE, lambda m: (m.header, convert.image_pixels(m)), SENSOR_QOS),
            cfg.camera_info: Input(
                CAMERA_INFO, lambda m: convert.lens_of_camera_info(m, cfg.rectified)
            ),
        },
        depth=8,
        max_bytes=2 * cam.width * cam.height * 3,  # images are latest-wins; camera_info small
    )
    image_pub = svc.bus.publisher(svc.bus.keys.image, latest=True)
    seq = 0
    svc.ready()
    for sample in svc.each(inbox):
        if sample.topic == cfg.camera_info:
            if (why := gate.offer(sample.value)) is None:
                svc.notes.pop("camera_info", None)
            else:
                svc.notes["camera_info"] = why
                svc.counters["camera_info_refused"] += 1
            continue
        header, pixels = sample.value
        lens = gate.lens
        if not gate.accepted or lens is None or pixels.shape[:2] != (lens.height, lens.width):
            svc.counters["images_held"] += 1
            if gate.accepted and lens is not None:
                svc.notes["image"] = f"images of {pixels.shape[1]}×{pixels.shape[0]} pixels"
            continue
        svc.notes.pop("image", None)
        image_pub.put(
            Image(
                seq=seq,
                stamp=convert.stamp_s(header),
                pose=None,
                pixels=pixels,
                render_ms=0.0,
                **lens.fields(),
            ).for_bus(sc.camera.encoding, sc.camera.jpeg_quality)
        )
        svc.seq, seq = seq, seq + 1
        svc.counters["published"] += 1


if __name__ == "__main__":
    service_main("ros2_camera", loop)
