"""Features: reference features from the desired view (asked from the camera, or read from
``features.reference_image`` and then served to the recorder), then per image: detect and
describe, ratio-test matching sorted best-first, robust homography; publish the matches with
the inlier mask and timings."""

from __future__ import annotations

import cv2
import numpy as np

from vservo.shared.geometry.lens import Lens, lens_of
from vservo.shared.messages import Image, Matches
from vservo.shared.runtime import Service, service_main
from vservo.shared.vision.pipeline import FeaturePipeline

REFERENCE_TIMEOUT_S = 60.0


def _reference(svc: Service) -> Image | None:
    sc = svc.require_scenario()
    if sc.features.reference_image:
        sc.check_reference()  # no file: a configuration error, which no restart mends
        path = sc.resolve(sc.features.reference_image)
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise RuntimeError(f"cannot read the reference image {path}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        lens = Lens.of_config(sc.camera).fields()  # taken with the live camera, whose lens counts
        return Image(seq=0, stamp=0.0, pose=np.zeros(3), pixels=rgb, render_ms=0.0, **lens)
    svc.log.info("waiting for the reference image on %s", svc.bus.keys.reference)
    return svc.fetch(svc.bus.keys.reference, Image.decode, "reference", REFERENCE_TIMEOUT_S)


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    keys = svc.bus.keys
    reference = _reference(svc)
    if reference is None:
        if not svc.loop_ending:
            raise RuntimeError(
                f"no reference image on {keys.reference} within {REFERENCE_TIMEOUT_S:.0f} s"
            )
        return
    if sc.features.reference_image:  # the file is the reference: the recorder asks for it
        served = reference.encode()
        svc.bus.queryable(keys.reference, lambda: served)
    pipeline = FeaturePipeline(sc.features, reference.pixels)
    svc.log.info("%d reference features (%s)", len(pipeline.reference), sc.features.detector)
    images = svc.inbox(depth=1)
    matches_pub = svc.bus.publisher(keys.matches)
    svc.ready()
    for image in svc.each(images):
        try:
            lens = lens_of(image)
        except ValueError as exc:
            svc.counters["images_refused"] += 1
            svc.notes["image"] = f"refused: {exc}"
            continue
        fm = pipeline.process(image.pixels, lens)
        matches_pub.put(
            Matches(
                seq=image.seq,
                stamp=image.stamp,
                desired_xy=fm.desired_xy,
                current_xy=fm.current_xy,
                score=fm.score,
                inlier=fm.inlier,
                homography=fm.H,
                keypoints_xy=fm.keypoints_xy,
                camera_matrix=lens.K,
                width=lens.width,
                height=lens.height,
                n_reference=len(pipeline.reference),
                detector=sc.features.detector,
                estimator=sc.features.estimator,
                # a real camera (no pose) renders nothing: its time is not 0 but none
                timings_ms={
                    **({"render": image.render_ms} if image.pose is not None else {}),
                    **fm.timings_ms,
                },
                stop_reason=fm.stop_reason,
                estimator_stats=fm.estimator_stats,
            )
        )
        svc.seq = image.seq
        svc.counters["published"] += 1


if __name__ == "__main__":
    service_main("features", loop)
