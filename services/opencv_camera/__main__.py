"""OpenCV camera: a camera that is not ROS (``camera.source = "opencv"``, ``camera.device``:
an index, a device, a video file, a stream URL) in place of the simulated camera, through
``shared.devices.video``. Frames go on latest-wins as the camera gives them, numbered from 0,
with the camera's intrinsics and lens (``[camera]``, or its ``camera.calibration`` file). A
device that cannot be opened, or stops delivering, ends the service with the reason (exit 2:
no restart reopens it in a loop); the robot holds still."""

from __future__ import annotations

from vservo.shared.bus import Inbox
from vservo.shared.devices.video import STALL_S, Frame, VideoSource
from vservo.shared.geometry.lens import Lens
from vservo.shared.messages import Image
from vservo.shared.runtime import Service, service_main


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    lens = Lens.of_config(sc.camera)
    frames: Inbox[Frame] = Inbox(depth=1)  # latest wins: a slow pipeline skips frames
    fields = lens.fields()
    with VideoSource(
        sc.camera_device,
        lens.width,
        lens.height,
        lambda f: frames.put("device", f, f.pixels.nbytes),
    ) as video:
        svc.log.info("%s: %d×%d, %s", sc.camera.device, lens.width, lens.height, lens.describe())
        image_pub = svc.bus.publisher(svc.bus.keys.image, latest=True)
        svc.ready()
        for frame in svc.each(frames, lambda: max(0.0, STALL_S - video.stalled_s())):
            if frame is None:
                video.check()  # raises once the camera stopped delivering
                continue
            image_pub.put(
                Image(
                    seq=frame.index,
                    stamp=frame.stamp,
                    pose=None,
                    pixels=frame.pixels,
                    render_ms=0.0,
                    **fields,
                ).for_bus(sc.camera.encoding, sc.camera.jpeg_quality)
            )
            svc.seq = frame.index
            svc.counters["published"] += 1
            svc.counters["skipped"] = frames.overflow_total()


if __name__ == "__main__":
    service_main("opencv_camera", loop)
