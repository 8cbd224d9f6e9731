"""ROS 2 bridge, in: a ROS 2 camera's ``image_raw`` and ``camera_info`` in place of the
simulated camera. Images go on as vservo images, numbered from 0, once a ``camera_info``
that agrees with ``[camera]`` has come; a disagreeing one holds them back, counted, and
says why in the status."""

from __future__ import annotations

from shared.messages import Image
from shared.ros2 import convert
from shared.ros2.node import Input, Ros2Node
from shared.ros2.wire import CAMERA_INFO, IMAGE, SENSOR_QOS
from shared.runtime import Service, service_main


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    cfg, cam = sc.ros2, sc.camera
    node = Ros2Node.of(svc.join(cfg.router), cfg, f"{cfg.node_name}_camera")
    image_bytes = cam.width * cam.height * 3
    inbox = node.subscribe(
        {
            cfg.image: Input(IMAGE, lambda m: (m.header, convert.image_pixels(m)), SENSOR_QOS),
            cfg.camera_info: Input(CAMERA_INFO, lambda m: convert.camera_info_mismatch(m, cam)),
        },
        depth=8,
        max_bytes=2 * image_bytes,  # images are latest-wins; camera_info is small
    )
    image_pub = svc.bus.publisher(svc.bus.keys.image, latest=True)
    info_seen, seq = False, 0
    svc.ready()
    for sample in svc.each(inbox):
        if sample.topic == cfg.camera_info:
            info_seen = sample.value is None
            if sample.value is None:
                svc.notes.pop("camera_info", None)
            else:
                svc.notes["camera_info"] = sample.value
                svc.counters["camera_info_refused"] += 1
            continue
        header, pixels = sample.value
        if not info_seen or pixels.shape[:2] != (cam.height, cam.width):
            svc.counters["images_held"] += 1
            if info_seen:
                svc.notes["image"] = f"images of {pixels.shape[1]}×{pixels.shape[0]} pixels"
            continue
        image_pub.put(
            Image(seq=seq, stamp=convert.stamp_s(header), pose=None, pixels=pixels, render_ms=0.0)
        )
        svc.seq, seq = seq, seq + 1
        svc.counters["published"] += 1


if __name__ == "__main__":
    service_main("ros2_camera", loop)
