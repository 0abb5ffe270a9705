from __future__ import annotations

import numpy as np
import pytest

from stack import msgs


def _roundtrip(message, typename):
    return msgs.decode(msgs.encode(message, typename), typename)


def test_pointcloud_roundtrip_is_a_view() -> None:
    rng = np.random.default_rng(0)
    pts = msgs.points_array(
        rng.normal(size=(1000, 3)).astype("f4"), rng.random(1000), rng.random(1000)
    )
    back = msgs.from_pointcloud2(
        _roundtrip(msgs.to_pointcloud2(pts, 7, "lidar"), "sensor_msgs/msg/PointCloud2")
    )
    assert back.tobytes() == pts.tobytes()
    assert back.base is not None  # a view of the payload, not a copy


def test_pointcloud_foreign_layout_converted() -> None:
    PF = msgs.PointField
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pad", "<f4"), ("intensity", "<f4")])
    arr = np.zeros(3, dt)
    arr["x"], arr["intensity"] = [1, 2, 3], [5, 6, 7]
    m = msgs.PointCloud2(
        header=msgs.header(0, "velodyne"),
        height=1,
        width=3,
        fields=[
            PF(name="x", offset=0, datatype=7, count=1),
            PF(name="y", offset=4, datatype=7, count=1),
            PF(name="z", offset=8, datatype=7, count=1),
            PF(name="intensity", offset=16, datatype=7, count=1),
        ],
        is_bigendian=False,
        point_step=20,
        row_step=60,
        data=arr.view(np.uint8),
        is_dense=True,
    )
    out = msgs.from_pointcloud2(m)
    assert out["x"].tolist() == [1, 2, 3] and out["intensity"].tolist() == [5, 6, 7]
    assert (out["t"] == 0).all()


def test_pointcloud_xyzi_layout_roundtrips_as_its_own_view() -> None:
    """A KITTI-layout cloud (16 bytes a point) keeps its own fields on the wire and back."""
    rng = np.random.default_rng(1)
    pts = np.zeros(500, msgs.XYZI_DTYPE)
    for name in msgs.XYZI_DTYPE.names:
        pts[name] = rng.normal(size=500)
    message = msgs.to_pointcloud2(pts, 3, "velodyne")
    assert message.point_step == 16
    assert [(f.name, f.offset, f.datatype) for f in message.fields] == [
        ("x", 0, 7),
        ("y", 4, 7),
        ("z", 8, 7),
        ("intensity", 12, 7),
    ]
    typename = "sensor_msgs/msg/PointCloud2"
    for back_msg in (
        _roundtrip(message, typename),
        msgs.decoder(typename)(bytes(msgs.encode(message, typename))),
    ):
        view = msgs.pointcloud2_view(back_msg)
        assert view.dtype.names == msgs.XYZI_DTYPE.names
        assert view.tobytes() == pts.tobytes()
        assert view.base is not None  # no copy
        ours = msgs.from_pointcloud2(back_msg)  # converted to the stack's layout, t = 0
        assert np.array_equal(ours["intensity"], pts["intensity"]) and not ours["t"].any()


def test_loan_of_another_layout_equals_encode() -> None:
    pts = np.zeros(7, msgs.XYZI_DTYPE)
    pts["z"] = np.arange(7)
    loan = msgs.loan_pointcloud2(7, 11, "velodyne", msgs.XYZI_DTYPE)
    loan.array[:] = pts
    assert bytes(loan.buffer) == bytes(
        msgs.encode(msgs.to_pointcloud2(pts, 11, "velodyne"), "sensor_msgs/msg/PointCloud2")
    )


@pytest.mark.parametrize(
    "dtype",
    [np.dtype("<f4"), np.dtype([("x", ">f4")]), np.dtype([("x", "<f4"), ("v", "<f4", (3,))])],
)
def test_pointcloud_refuses_layouts_it_cannot_describe(dtype: np.dtype) -> None:
    with pytest.raises(TypeError, match=r"PointCloud2|structured"):
        msgs.to_pointcloud2(np.zeros(2, dtype), 0, "lidar")


def test_pointcloud_view_keeps_other_types_and_rejects_bad_sizes() -> None:
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "<u2"), ("time", "<f8")])
    pts = np.zeros(4, dt)
    pts["ring"], pts["time"] = [1, 2, 3, 4], [0.5, 0.6, 0.7, 0.8]
    message = msgs.to_pointcloud2(pts, 0, "ouster")
    view = msgs.pointcloud2_view(message)
    assert view["ring"].tolist() == [1, 2, 3, 4] and view["time"].tolist() == [0.5, 0.6, 0.7, 0.8]
    message.width = 5
    with pytest.raises(ValueError, match="bytes"):
        msgs.pointcloud2_view(message)


def test_pointcloud_inconsistent_size_rejected() -> None:
    m = msgs.to_pointcloud2(msgs.points_array(np.zeros((4, 3), "f4")), 0, "lidar")
    m.width = 5
    with pytest.raises(ValueError, match="bytes"):
        msgs.from_pointcloud2(m)


@pytest.mark.parametrize(
    "enc,shape,dtype",
    [
        ("rgb8", (48, 64, 3), np.uint8),
        ("32FC1", (48, 64), np.float32),
        ("mono16", (5, 7), np.uint16),
    ],
)
def test_image_roundtrip(enc, shape, dtype) -> None:
    arr = (np.random.default_rng(1).random(shape) * 200).astype(dtype)
    back = msgs.from_image(
        _roundtrip(msgs.to_image(arr, 3, "camera_optical", enc), "sensor_msgs/msg/Image")
    )
    assert back.dtype == dtype and np.array_equal(back, arr)


def test_imu_odometry_path_tf_roundtrip() -> None:
    stamp, a, g = msgs.from_imu(
        _roundtrip(
            msgs.to_imu(42, "imu", np.array([0.1, 0.2, 9.8]), np.array([0.01, 0, -0.02])),
            "sensor_msgs/msg/Imu",
        )
    )
    assert stamp == 42 and np.allclose(a, [0.1, 0.2, 9.8]) and np.allclose(g, [0.01, 0, -0.02])
    cov = np.diag(np.arange(1, 7, dtype=float))
    od = msgs.from_odometry(
        _roundtrip(
            msgs.to_odometry(
                5_000_000_001,
                "map",
                "base_link",
                np.array([1, 2, 3]),
                np.array([0, 0, 0.6, 0.8]),
                np.array([0.5, 0, 0]),
                pose_covariance=cov,
            ),
            "nav_msgs/msg/Odometry",
        )
    )
    assert (
        od.stamp_ns == 5_000_000_001
        and np.allclose(od.position, [1, 2, 3])
        and np.allclose(od.pose_covariance, cov)
    )
    path = np.array([[0, 0, 0], [1, 0.5, 0.3], [2, 1, -2.0]])
    assert np.allclose(
        msgs.from_path(_roundtrip(msgs.to_path(0, "map", path), "nav_msgs/msg/Path")), path
    )
    tf = msgs.from_tf(
        _roundtrip(
            msgs.to_tf(
                [("base_link", "lidar", np.array([0.1, 0, 0.4]), np.array([0, 0, 0, 1.0]))], 9
            ),
            "tf2_msgs/msg/TFMessage",
        )
    )
    assert (
        tf[0][:2] == ("base_link", "lidar")
        and np.allclose(tf[0][2], [0.1, 0, 0.4])
        and tf[0][4] == 9
    )


def test_occupancy_and_grid_map_roundtrip() -> None:
    cost = np.array([[0.0, 0.5, np.nan], [1.0, 0.25, 0.0]])
    back, res, origin = msgs.from_occupancy_grid(
        _roundtrip(
            msgs.to_occupancy_grid(cost, 0.1, np.array([2.0, -1.0]), 0, "map"),
            "nav_msgs/msg/OccupancyGrid",
        )
    )
    assert res == pytest.approx(0.1) and np.allclose(origin, [2, -1])
    assert np.allclose(back, cost, equal_nan=True)
    layers = {"elevation": np.arange(12, dtype="f4").reshape(3, 4), "cost": np.ones((3, 4), "f4")}
    gm = _roundtrip(
        msgs.to_grid_map(layers, 0.2, np.array([1.0, 2.0]), 0, "map"), "grid_map_msgs/msg/GridMap"
    )
    # grid_map: the pose is the map centre; storage cell (0, 0) is the +x,+y corner.
    assert gm.info.pose.position.x == pytest.approx(
        1.0 + 0.4
    ) and gm.info.pose.position.y == pytest.approx(2.0 + 0.3)
    assert gm.data[0].data[0] == layers["elevation"][-1, -1]
    out, res, origin = msgs.from_grid_map(gm)
    assert np.array_equal(out["elevation"], layers["elevation"]) and np.allclose(origin, [1, 2])


def test_from_dict_defaults_and_errors() -> None:
    m = msgs.from_dict("geometry_msgs/msg/TwistStamped", {"twist": {"linear": {"x": 0.5}}})
    assert m.twist.linear.x == 0.5 and m.twist.angular.z == 0.0
    with pytest.raises(ValueError, match="linaer"):
        msgs.from_dict("geometry_msgs/msg/TwistStamped", {"twist": {"linaer": {"x": 0.5}}})
    with pytest.raises(ValueError, match="expected a number"):
        msgs.from_dict("geometry_msgs/msg/Twist", {"linear": {"x": "fast"}})


def test_registry_lookup_suggests() -> None:
    assert msgs.topic("/odom").type == "nav_msgs/msg/Odometry"
    with pytest.raises(KeyError, match="/odom"):
        msgs.topic("/odon")
    for spec in msgs.TOPICS.values():  # every registered type is known to the typestore
        assert msgs.ros_type_hash(spec.type).startswith("RIHS01_")


def test_loans_serialise_in_place_identically() -> None:
    rng = np.random.default_rng(3)
    pts = msgs.points_array(rng.normal(size=(5000, 3)).astype("f4"), rng.random(5000))
    loan = msgs.loan_pointcloud2(len(pts), 0, "lidar")
    loan.array[:] = pts
    loan.set_stamp(1_500_000_000_123)
    ref = msgs.TYPESTORE.serialize_cdr(
        msgs.to_pointcloud2(pts, 1_500_000_000_123, "lidar"), "sensor_msgs/msg/PointCloud2"
    )
    assert bytes(loan.buffer) == bytes(ref)
    img = rng.integers(0, 255, (40, 30, 3), np.uint8)
    li = msgs.loan_image(40, 30, 9, "camera_optical", "rgb8")
    li.array[:] = img
    assert bytes(li.buffer) == bytes(
        msgs.TYPESTORE.serialize_cdr(
            msgs.to_image(img, 9, "camera_optical", "rgb8"), "sensor_msgs/msg/Image"
        )
    )


def test_blob_fast_path_equals_reference_encoder() -> None:
    rng = np.random.default_rng(4)
    pts = msgs.points_array(rng.normal(size=(50_000, 3)).astype("f4"))  # > 64 KiB: fast path
    m = msgs.to_pointcloud2(pts, 5, "lidar")
    m.is_dense = False
    assert bytes(msgs.encode(m, "sensor_msgs/msg/PointCloud2")) == bytes(
        msgs.TYPESTORE.serialize_cdr(m, "sensor_msgs/msg/PointCloud2")
    )
