"""The perception process on loopback: a simulated camera frame in, free space and objects out."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from perception.node import PerceptionNode, PerceptionNodeConfig
from stack import msgs
from stack.bus import Bus, BusConfig
from stack.paths import data_root

pytestmark = pytest.mark.integration


def _frame() -> np.ndarray:
    path = data_root() / "camvid" / "val" / "images"
    files = sorted(path.glob("*.jpg")) if path.exists() else []
    if not files:
        pytest.skip(f"CamVid frames not found under {path} (set CURBSIDE_DATA)")
    from PIL import Image

    return np.asarray(Image.open(files[0]).convert("RGB"))


def test_free_space_and_objects_published(router_endpoint: str) -> None:
    img = _frame()
    cfg = BusConfig(connect=[router_endpoint])
    node = PerceptionNode(PerceptionNodeConfig(objects_rate_hz=100.0), cfg, use_sim_time=False)
    spinner = threading.Thread(target=node.spin, daemon=True)
    spinner.start()
    got: dict[str, object] = {}
    done = threading.Event()
    with Bus("camera", cfg) as cam:
        cam.subscriber("/perception/free_space", lambda it: got.setdefault("free", it.message))

        def on_objects(it) -> None:
            got["objects"] = it.message
            done.set()

        cam.subscriber("/perception/objects", on_objects)
        pub = cam.publisher("/camera/image_raw")
        time.sleep(0.3)
        bad = msgs.to_image(np.zeros((4, 4), np.float32), 1, "camera_optical", "32FC1")
        pub.publish(bad)  # wrong encoding: counted, skipped
        pub.publish(msgs.to_image(img, 123_000_000_000, "camera_optical", "rgb8"))
        assert done.wait(60), "no /perception/objects"
    node.shutdown()
    spinner.join(2)
    inp = node.inputs["/camera/image_raw"]
    node.close()
    free = msgs.from_image(got["free"])
    assert free.shape == img.shape[:2] and free.dtype == np.float32
    assert float(free.min()) >= 0.0 and float(free.max()) <= 1.0
    # CamVid frames are street scenes: the bottom centre is road or pavement
    h, w = free.shape
    assert free[int(0.85 * h) :, w // 3 : 2 * w // 3].mean() > 0.5
    objs = got["objects"]
    assert msgs.stamp_to_ns(objs.header.stamp) == 123_000_000_000
    assert "door" in objs.vocabulary
    for d in objs.detections:
        assert len(d.embedding) == 384 and d.x_min < d.x_max and d.y_min < d.y_max
        assert d.mask.height == d.y_max - d.y_min and d.mask.width == d.x_max - d.x_min
    assert inp.invalid == 1
