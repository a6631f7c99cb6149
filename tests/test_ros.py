"""ROS bags in and out, made here with rosbags' own writers from tiny renders with known joint states and camera."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from robloc.dataset.format import Dataset
from robloc.dataset.generate import generate
from robloc.dataset.presets import preset_config
from robloc.errors import InputError
from robloc.infer import Localiser
from robloc.robots import load_robot
from robloc.ros.bags import Bag, decode_image, match_joint_names
from robloc.ros.messages import header, make, serialize, typestore
from robloc.ros.predict import BagOptions, predict_bag

T0 = 1_700_000_000 * 10**9  # the first image's stamp (ns)
STEP = 10**9 // 5  # images at 5 Hz
PREFIX = "ur10_"  # ur_robot_driver's tf_prefix


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bag_frames") / "frames"
    generate(preset_config("tiny", frames=3, size=(256, 212)), root, seed=3, progress=False)
    return root


def write_bag(
    path: Path, data, ros1: bool, encoding: str = "rgb8", camera_info: bool = True, joint_gap_s: float = 0.0,
    tf: bool = False,
) -> list[np.ndarray]:  # fmt: skip
    """A bag of ``data``'s frames (a Dataset, or (intrinsics, [(rgb, q)])) as a camera driver and ur_robot_driver
    record them; returns the joint angles."""
    if isinstance(data, Dataset):
        K, shots = data.intrinsics, [(data.rgb(f), f.q) for f in data.frames]
    else:
        K, shots = data
    ts = typestore(ros1)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import Writer

        writer = Writer(path, version=9)
    names = [PREFIX + n for n in load_robot("ur10").joint_names]
    qs = []
    with writer:
        image_c = writer.add_connection("/camera/color/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        if camera_info:
            info_c = writer.add_connection("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        joint_c = writer.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
        if tf:  # the camera moves: base -> camera_link per frame, and camera_link -> the optical frame, static
            tf_c = writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
            static_c = writer.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
            link_to_optical = np.eye(4)
            link_to_optical[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # the optical frame in camera_link
            writer.write(
                static_c,
                T0 - 1,
                serialize(
                    ts,
                    tf_message(ts, T0, "camera_link", "camera_color_optical_frame", link_to_optical),
                    "tf2_msgs/msg/TFMessage",
                    ros1,
                ),
            )
        k = np.array([K.fx, 0, K.cx, 0, K.fy, 0, 0, 0, 1], np.float64)
        k[5] = K.cy
        for i, (rgb, q) in enumerate(shots):
            t = T0 + i * STEP
            pixels = rgb[..., ::-1] if encoding == "bgr8" else rgb if encoding == "rgb8" else rgb[..., 0]
            channels = 1 if pixels.ndim == 2 else 3
            image = make(
                ts, "sensor_msgs/msg/Image", header=header(ts, t, "camera_color_optical_frame"), height=K.height,
                width=K.width, encoding=encoding, step=K.width * channels, data=np.ascontiguousarray(pixels).ravel(),
            )  # fmt: skip
            writer.write(image_c, t + 5_000_000, serialize(ts, image, "sensor_msgs/msg/Image", ros1))
            if camera_info:
                kw = {"K" if ros1 else "k": k, "D" if ros1 else "d": np.zeros(5)}
                info = make(
                    ts, "sensor_msgs/msg/CameraInfo", header=header(ts, t, "camera_color_optical_frame"),
                    height=K.height, width=K.width, distortion_model="plumb_bob", **kw,
                )  # fmt: skip
                writer.write(info_c, t + 5_000_000, serialize(ts, info, "sensor_msgs/msg/CameraInfo", ros1))
            q = np.asarray(q, np.float64)
            qs.append(q)
            if tf:
                T_base_link = np.linalg.inv(link_to_optical @ data.frames[i].T_cam_base)
                msg = tf_message(ts, t, "base", "camera_link", T_base_link)
                writer.write(tf_c, t, serialize(ts, msg, "tf2_msgs/msg/TFMessage", ros1))
            gripper = make(ts, "sensor_msgs/msg/JointState", header=header(ts, t, ""), name=["finger_joint"],
                           position=np.array([0.3]))  # another publisher on the same topic  # fmt: skip
            writer.write(joint_c, t, serialize(ts, gripper, "sensor_msgs/msg/JointState", ros1))
            for dt in (-0.02, 0.02):  # joint states either side of the image, the same angles
                tj = t + int((dt + np.sign(dt) * (joint_gap_s if i else 0.0)) * 1e9)  # the first frame's in time
                js = make(ts, "sensor_msgs/msg/JointState", header=header(ts, tj, ""), name=names, position=q)
                writer.write(joint_c, tj, serialize(ts, js, "sensor_msgs/msg/JointState", ros1))
    return qs


def tf_message(ts, t: int, parent: str, child: str, T: np.ndarray):
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    transform = make(
        ts, "geometry_msgs/msg/Transform",
        translation=make(ts, "geometry_msgs/msg/Vector3", x=T[0, 3], y=T[1, 3], z=T[2, 3]),
        rotation=make(ts, "geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w),
    )  # fmt: skip
    stamped = make(ts, "geometry_msgs/msg/TransformStamped", header=header(ts, t, parent), child_frame_id=child,
                   transform=transform)  # fmt: skip
    return make(ts, "tf2_msgs/msg/TFMessage", transforms=[stamped])


def read_topic(path: Path, topic: str) -> list[tuple[int, object]]:
    with Bag(path) as bag:
        return [(t, msg) for t, msg, _ in bag.messages(topic)]


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_predict_on_a_bag_writes_answers_that_read_back_with_their_stamps(frames, tmp_path, ros1):
    data = Dataset(frames)
    bag_path = tmp_path / ("in.bag" if ros1 else "in")
    qs = write_bag(bag_path, data, ros1, encoding="bgr8" if ros1 else "rgb8")
    loc = Localiser.from_pretrained()
    opts = BagOptions(joint_states_topic="/joint_states")
    lines, answers = predict_bag(loc, bag_path, tmp_path / "out", opts, robot="ur10")
    records = [json.loads(line) for line in lines.read_text().splitlines()]
    assert [r["stamp_ns"] for r in records] == [T0 + i * STEP for i in range(len(data.frames))]
    # the answers: the transform and the joint angles of each frame the robot was found in, and every frame's mask
    masks = read_topic(answers, "/robloc/mask")
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in masks] == [r["stamp_ns"] for r in records]
    found = [r for r in records if r["robot_found"] and r["T_cam_base"] is not None]
    assert found  # the shipped model finds these renders' robot; a frame it missed gets no transform
    tfs = read_topic(answers, "/tf")
    assert len(tfs) == len(found)
    for (_, tf), r in zip(tfs, found, strict=True):
        (t,) = tf.transforms
        assert t.header.frame_id == "camera_color_optical_frame" and t.child_frame_id == "robloc_base"
        v, q = t.transform.translation, t.transform.rotation
        np.testing.assert_allclose([v.x, v.y, v.z], r["T_cam_base_translation"], atol=1e-6)
        from scipy.spatial.transform import Rotation

        R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()  # the base's orientation in the camera frame
        np.testing.assert_allclose(R, np.array(r["T_cam_base"])[:3, :3], atol=1e-5)
    joints = read_topic(answers, "/robloc/joint_states")
    assert len(joints) == len(found)
    for (_, js), r in zip(joints, found, strict=True):
        i = records.index(r)
        assert list(js.name) == [PREFIX + n for n in load_robot("ur10").joint_names]
        np.testing.assert_allclose(js.position, qs[i], atol=1e-9)  # the bag's angles were given to the fit
        assert r["joint_angles_given"]
    m = masks[0][1]
    assert m.encoding == "mono8" and (m.width, m.height) == (data.intrinsics.width, data.intrinsics.height)
    assert len(read_topic(answers, "/robloc/keypoints")) == len(records)
    if not ros1:  # a ROS 2 answers bag is MCAP: its .mcap file alone reads too, as Foxglove opens it
        (mcap,) = answers.glob("*.mcap")
        assert len(read_topic(mcap, "/robloc/mask")) == len(records)
    # an answers bag is replaced by the next run; anything else in its place is not
    predict_bag(loc, bag_path, tmp_path / "out", opts, robot="ur10")
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="is not a robloc answers bag"):
        predict_bag(loc, bag_path, tmp_path / "out2", BagOptions(bag_out=precious), robot="ur10")
    assert (precious / "notes.txt").read_text() == "mine"
    # --every and --start/--end choose the frames
    lines, _ = predict_bag(loc, bag_path, tmp_path / "some", BagOptions(every=2), robot="ur10")
    assert [json.loads(x)["frame"] for x in lines.read_text().splitlines()] == [0, 2]
    lines, _ = predict_bag(loc, bag_path, tmp_path / "late", BagOptions(start_s=0.1), robot="ur10")
    assert [json.loads(x)["frame"] for x in lines.read_text().splitlines()] == [1, 2]  # numbered on the topic


def test_bad_bags_get_one_line_and_keep_the_frames_done(frames, tmp_path):
    data = Dataset(frames)
    mono = tmp_path / "mono.bag"
    write_bag(mono, data, ros1=True, encoding="mono8")
    loc = Localiser.from_pretrained()
    with pytest.raises(InputError, match="has no topic /nope; its topics: /camera/color/camera_info"):
        predict_bag(loc, mono, tmp_path / "o1", BagOptions(image_topic="/nope"))
    with pytest.raises(InputError, match="encoding 'mono8'"):
        predict_bag(loc, mono, tmp_path / "o2", BagOptions())
    blind = tmp_path / "blind.bag"
    write_bag(blind, data, ros1=True, camera_info=False)
    with pytest.raises(InputError, match="no camera_info topic: give the camera's intrinsics with --intrinsics"):
        predict_bag(loc, blind, tmp_path / "o3", BagOptions())
    late = tmp_path / "late.bag"
    write_bag(late, data, ros1=True, joint_gap_s=0.5)
    with pytest.raises(InputError, match=r"image 1 of .* no joint state within 0\.05 s.*1 frames before it are in"):
        predict_bag(loc, late, tmp_path / "o4", BagOptions(joint_states_topic="/joint_states"), robot="ur10")
    # the frame before the bad one is kept, in both outputs
    assert len((tmp_path / "o4" / "late.jsonl").read_text().splitlines()) == 1
    assert len(read_topic(tmp_path / "o4" / "late.robloc.bag", "/robloc/mask")) == 1
    # a bag cut short (its index lost)
    whole = tmp_path / "whole.bag"
    write_bag(whole, data, ros1=True)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(whole.read_bytes()[: int(whole.stat().st_size * 0.6)])
    with pytest.raises(InputError, match=r"cut\.bag is not a readable ROS bag"):
        predict_bag(loc, cut, tmp_path / "o5", BagOptions())
    # the command line: one line, exit 2
    args = ["predict", str(mono), "--out", str(tmp_path / "cli")]
    out = subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("robloc: error: image 0 of /camera/color/image_raw")


def test_joint_names_are_matched_with_prefixes_and_states_interpolated_in_time():
    wanted = ["shoulder_pan_joint", "elbow_joint"]
    assert match_joint_names(["ur10_elbow_joint", "ur10_shoulder_pan_joint"], wanted, None, "x") == [1, 0]
    assert match_joint_names(["arm/shoulder_pan_joint", "arm/elbow_joint"], wanted, None, "x") == [0, 1]
    two = ["left_shoulder_pan_joint", "left_elbow_joint", "right_shoulder_pan_joint", "right_elbow_joint"]
    with pytest.raises(InputError, match="--joint-prefix"):
        match_joint_names(two, wanted, None, "x")
    assert match_joint_names(two, wanted, "right_", "x") == [2, 3]
    with pytest.raises(InputError, match="no joint 'elbow_joint'"):
        match_joint_names(["shoulder_pan_joint"], wanted, None, "x")
    from robloc.ros.bags import JointStates

    js = JointStates(np.array([0, 100_000_000]), np.array([[0.0, 1.0], [1.0, 3.0]]), wanted)
    np.testing.assert_allclose(js.at(25_000_000, 0.1), [0.25, 1.5])  # between two states: interpolated
    np.testing.assert_allclose(js.at(130_000_000, 0.05), [1.0, 3.0])  # past the last: the nearest, if close
    assert js.at(300_000_000, 0.05) is None


def test_images_are_taken_as_files_are():
    ts = typestore(False)

    def image(encoding: str, pixels: np.ndarray):
        channels = 1 if pixels.ndim == 2 else pixels.shape[2]
        h, w = pixels.shape[:2]
        return make(ts, "sensor_msgs/msg/Image", height=h, width=w, encoding=encoding, step=w * channels,
                    data=pixels.ravel())  # fmt: skip

    rgb = np.random.default_rng(0).integers(0, 256, (40, 50, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_image(image("rgb8", rgb), "sensor_msgs/msg/Image", "i"), rgb)
    np.testing.assert_array_equal(decode_image(image("bgr8", rgb[..., ::-1].copy()), "sensor_msgs/msg/Image", "i"), rgb)
    opaque = np.concatenate([rgb[..., ::-1], np.full((40, 50, 1), 255, np.uint8)], -1)
    np.testing.assert_array_equal(decode_image(image("bgra8", opaque), "sensor_msgs/msg/Image", "i"), rgb)
    opaque[0, 0, 3] = 0
    with pytest.raises(InputError, match="transparent"):
        decode_image(image("bgra8", opaque), "sensor_msgs/msg/Image", "i")
    with pytest.raises(InputError, match="16UC1"):
        decode_image(image("16UC1", np.zeros((40, 100), np.uint8)), "sensor_msgs/msg/Image", "i")
    import cv2

    smooth = np.zeros((40, 50, 3), np.uint8)
    smooth[..., 0] = np.linspace(0, 250, 50)[None]  # red across, blue down: a colour swap would show
    smooth[..., 2] = np.linspace(0, 250, 40)[:, None]
    jpeg = cv2.imencode(".jpg", smooth[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])[1]
    compressed = make(ts, "sensor_msgs/msg/CompressedImage", format="jpeg", data=jpeg.ravel())
    decoded = decode_image(compressed, "sensor_msgs/msg/CompressedImage", "i")
    assert decoded.shape == smooth.shape and np.abs(decoded.astype(int) - smooth).mean() < 3


# -- calibration --------------------------------------------------------------------------------------------------
def test_calibrate_recovers_a_known_camera_pose_from_noisy_keypoints_and_leaves_out_wrong_readings():
    from robloc.camera import Intrinsics, look_at
    from robloc.fit import Observation
    from robloc.infer.calibrate import calibrate

    rng = np.random.default_rng(0)
    robot = load_robot("ur5")
    K = Intrinsics.kinect_v2()
    T = look_at(np.array([1.8, -1.2, 1.1]), np.array([0.0, 0.0, 0.3]))
    qs, observations = [], []
    for i in range(10):
        q = rng.uniform(-1.5, 1.5, robot.n_joints)
        cam = (T[:3, :3] @ robot.keypoints(q).T).T + T[:3, 3]
        px = K.project(cam) + rng.normal(0, 1.0, (robot.n_keypoints, 2))
        z = cam[:, 2] * (1 + rng.normal(0, 0.03, robot.n_keypoints))
        if i == 3:  # a wrong reading: the keypoints on something else
            px, z = px + 60.0, z * 1.5
        qs.append(q)
        observations.append(Observation(px, z, np.ones(robot.n_keypoints)))
    observations[7] = None  # nothing found there
    cal = calibrate(robot, observations, qs, K, [f"image{i}" for i in range(10)])
    assert cal.used == 8 and not cal.frames[3].used and not cal.frames[7].used
    assert np.linalg.norm(cal.T_cam_base[:3, 3] - T[:3, 3]) < 0.01
    angle = np.degrees(np.arccos(np.clip((np.trace(cal.T_cam_base[:3, :3] @ T[:3, :3].T) - 1) / 2, -1, 1)))
    assert angle < 0.5
    # the single images, fitted from their pixels alone (CALIBRATION_DEPTH_WEIGHT 0: 8 keypoints with a pixel's
    # noise each), spread a few centimetres about the joint pose, which all ten pin to under one
    assert 0 < cal.translation_spread_m < 0.08
    d = cal.to_yaml_dict("camera_color_optical_frame", "base")
    assert d["frames_used"] == 8 and len(d["left_out"]) == 2
    assert "--frame-id camera_color_optical_frame --child-frame-id base" in d["static_transform_publisher"]["ros2"]
    with pytest.raises(InputError, match="only 2 of 3 images"):
        calibrate(robot, [observations[0], observations[1], None], qs[:3], K, ["a", "b", "c"])


@pytest.mark.slow
def test_the_calibrate_command_on_a_bag_finds_a_fixed_camera(frames, tmp_path):
    import yaml

    from robloc.camera import Intrinsics, look_at
    from robloc.render import Renderer, SceneConfig

    robot = load_robot("ur10")
    K = Intrinsics.kinect_v2().scaled(256, 212)
    T = look_at(np.array([2.2, -1.6, 1.3]), np.array([0.0, 0.0, 0.5]))  # a camera on a tripod
    rng = np.random.default_rng(1)
    shots = []
    with Renderer(robot, K, SceneConfig()) as r:
        for _ in range(6):
            q = np.array([rng.uniform(-1, 1), rng.uniform(-2, -0.8), rng.uniform(0.5, 2), rng.uniform(-2, 0),
                          rng.uniform(-2, 2), 0.0])  # fmt: skip
            shots.append((r.render(q, T).rgb, q))
    bag_path = tmp_path / "in.bag"
    write_bag(bag_path, (K, shots), ros1=True)
    args = ["calibrate", str(bag_path), "--joint-states-topic", "/joint_states", "--robot", "ur10",
            "--out", str(tmp_path / "calib.yaml"), "--video", str(tmp_path / "calib.mp4"),
            "--suggest", "3"]  # fmt: skip
    out = subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    # the check a person looks at: the robot drawn at the calibrated pose over each image, and the bag's video
    import cv2

    sheet = cv2.imread(str(tmp_path / "calib.png"))
    assert sheet is not None and sheet.shape[1] == 4 * 320 and "calib.png" in out.stdout
    green = (sheet[..., 1] > 180) & (sheet[..., 0] < 120) & (sheet[..., 2] < 120)  # the outlines of used images
    assert green.sum() > 200
    video = cv2.VideoCapture(str(tmp_path / "calib.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 6 and int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 256
    video.release()
    assert not list(tmp_path.glob(".*.tmp*"))  # nothing half-written left beside them
    # the next configurations to record: three, within the limits, and as URScript moves
    nxt = yaml.safe_load((tmp_path / "calib-next.yaml").read_text())
    q_next = np.array(nxt["joint_angles_rad"])
    assert q_next.shape == (3, 6) and nxt["joint_names"] == list(robot.joint_names)
    assert (q_next >= robot.sampling_limits[:, 0] - 1e-6).all() and (q_next <= robot.sampling_limits[:, 1] + 1e-6).all()
    after, now = nxt["uncertainty_1sigma"]["predicted_after"], nxt["uncertainty_1sigma"]["now"]
    assert after["rotation_deg"] < now["rotation_deg"]
    assert (tmp_path / "calib-next.script").read_text().count("movej([") == 3
    cal = yaml.safe_load((tmp_path / "calib.yaml").read_text())
    assert cal["parent_frame"] == "camera_color_optical_frame" and cal["child_frame"] == "base"
    assert cal["frames_seen"] == 6 and cal["frames_used"] >= 4
    np.testing.assert_allclose(np.array(cal["T_base_cam"]) @ np.array(cal["T_cam_base"]), np.eye(4), atol=1e-5)
    # the shipped model on these renders: about 3 cm (measured when this test was written)
    assert np.linalg.norm(np.array(cal["translation"]) - T[:3, 3]) < 0.10
    np.testing.assert_allclose(np.array(cal["T_cam_base"])[:3, 3], cal["translation"])
    assert cal["silhouettes"]["images"] == cal["frames_used"]  # the pose refined against every used image's outline
    # ... where the robot drawn at the answer covers the images' masks: not doubtful, no warning
    assert cal["silhouettes"]["iou_median"] > 0.5 and not cal["silhouettes"]["doubtful"] and "warning" not in out.stderr
    # ... and left out on request: the keypoints' pose, elsewhere
    args = ["calibrate", str(bag_path), "--joint-states-topic", "/joint_states", "--robot", "ur10",
            "--out", str(tmp_path / "keypoints.yaml"), "--keypoints-only"]  # fmt: skip
    out = subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    alone = yaml.safe_load((tmp_path / "keypoints.yaml").read_text())
    assert alone["silhouettes"] is None and alone["frames_used"] == cal["frames_used"]
    assert not np.allclose(alone["translation"], cal["translation"], atol=1e-4)
    # image files without intrinsics: one line
    data = Dataset(frames)
    csv_path = tmp_path / "joints.csv"
    csv_path.write_text("image,q1,q2\n" + "".join(f"{data.root / f.rgb},0.1,0.2\n" for f in data.frames))
    args = ["calibrate", str(csv_path), "--intrinsics", str(tmp_path / "none.yaml"), "--out", str(tmp_path / "c.yaml")]
    out = subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "none.yaml" in out.stderr


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_a_recording_imported_from_its_bag_has_the_renders_labels(frames, tmp_path, ros1):
    from robloc.ros.dataset import import_bag

    data = Dataset(frames)
    bag_path = tmp_path / ("in.bag" if ros1 else "in")
    write_bag(bag_path, data, ros1, tf=True)
    opts = BagOptions(joint_states_topic="/joint_states")
    root = import_bag(bag_path, "ur10", tmp_path / "imported", opts, tf_frames=("camera_color_optical_frame", "base"),
                      progress=False)  # fmt: skip
    imported = Dataset(root)
    assert len(imported.frames) == len(data.frames)
    checked = False
    for a, b in zip(imported.frames, data.frames, strict=True):
        np.testing.assert_allclose(a.q, b.q, atol=1e-6)
        np.testing.assert_allclose(a.T_cam_base, b.T_cam_base, atol=1e-5)
        assert np.abs(imported.rgb(a).astype(int) - data.rgb(b).astype(int)).mean() < 3  # JPEG once more
        if b.robot == "ur10":  # the bag's robot: the same keypoints, and the mask but where props hid the robot
            np.testing.assert_allclose(a.keypoints_cam, b.keypoints_cam, atol=1e-5)
            np.testing.assert_allclose(a.keypoints_px, b.keypoints_px, atol=1e-3)
            assert not (data.mask(b) & ~imported.mask(a)).any()
            checked = True
    assert checked
    # a fixed calibration instead of TF, and the errors
    extrinsics = tmp_path / "calib.yaml"
    extrinsics.write_text("T_cam_base: " + json.dumps(data.frames[0].T_cam_base.tolist()) + "\n")
    fixed = Dataset(import_bag(bag_path, "ur10", tmp_path / "fixed", opts, extrinsics=extrinsics, progress=False))
    np.testing.assert_allclose(fixed.frames[1].T_cam_base, data.frames[0].T_cam_base, atol=1e-6)
    with pytest.raises(InputError, match="no chain from 'camera_color_optical_frame' to 'tool0'"):
        import_bag(bag_path, "ur10", tmp_path / "x", opts, tf_frames=("camera_color_optical_frame", "tool0"))
    with pytest.raises(InputError, match="--extrinsics FILE or --tf-frames"):
        import_bag(bag_path, "ur10", tmp_path / "y", opts)


def _odd_bag(path: Path, data: Dataset, images: str = "raw", info_size: tuple[int, int] | None = None,
             joint_names: list[str] | None = None) -> None:  # fmt: skip
    """A ROS 1 bag that is wrong in one way: ``images`` "none" (no image topic), "junk" (CompressedImage frames
    that do not decode) or "raw"; ``info_size``: camera_info for another image size; ``joint_names``: the joint
    states' names (some of the robot's missing)."""
    from rosbags.rosbag1 import Writer

    ts, K = typestore(True), data.intrinsics
    with Writer(path) as writer:
        joint_c = writer.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
        if images == "junk":
            image_c = writer.add_connection("/camera/image/compressed", "sensor_msgs/msg/CompressedImage", typestore=ts)
        elif images == "raw":
            image_c = writer.add_connection("/camera/color/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        info_c = writer.add_connection("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        for i, f in enumerate(data.frames):
            t = T0 + i * STEP
            if images == "junk":
                msg = make(ts, "sensor_msgs/msg/CompressedImage", header=header(ts, t, "cam"), format="jpeg",
                           data=np.frombuffer(b"\xff\xd8 not a jpeg", np.uint8))  # fmt: skip
                writer.write(image_c, t, serialize(ts, msg, "sensor_msgs/msg/CompressedImage", True))
            elif images == "raw":
                rgb = data.rgb(f)
                msg = make(ts, "sensor_msgs/msg/Image", header=header(ts, t, "cam"), height=K.height, width=K.width,
                           encoding="rgb8", step=K.width * 3, data=rgb.ravel())  # fmt: skip
                writer.write(image_c, t, serialize(ts, msg, "sensor_msgs/msg/Image", True))
            w, h = info_size or (K.width, K.height)
            k = np.array([K.fx, 0, K.cx, 0, K.fy, K.cy, 0, 0, 1], np.float64)
            info = make(ts, "sensor_msgs/msg/CameraInfo", header=header(ts, t, "cam"), height=h, width=w,
                        distortion_model="plumb_bob", K=k, D=np.zeros(5))  # fmt: skip
            writer.write(info_c, t, serialize(ts, info, "sensor_msgs/msg/CameraInfo", True))
            names = joint_names or [PREFIX + n for n in load_robot("ur10").joint_names]
            js = make(ts, "sensor_msgs/msg/JointState", header=header(ts, t, ""), name=names,
                      position=np.asarray(f.q[: len(names)], np.float64))  # fmt: skip
            writer.write(joint_c, t, serialize(ts, js, "sensor_msgs/msg/JointState", True))


def test_bags_wrong_in_other_ways_get_one_line(frames, tmp_path):
    """No image topic, compressed frames that do not decode, camera_info for another size, joint states without
    some of the robot's joints: each one line (the command line: exit 2, no traceback)."""
    data = Dataset(frames)
    K = data.intrinsics
    cases = {
        "none": ({"images": "none"}, {}, "has no image topic"),
        "junk": ({"images": "junk"}, {}, "is not a readable compressed image"),
        "sized": ({"info_size": (K.width * 2, K.height * 2)}, {}, f"{K.width}x{K.height}"),
        "joints": ({"joint_names": [PREFIX + "shoulder_pan_joint"]}, {"joint_states_topic": "/joint_states"},
                   "has no joint 'shoulder_lift_joint'"),
    }  # fmt: skip
    loc = Localiser.from_pretrained()
    for name, (kind, options, words) in cases.items():
        bag = tmp_path / f"{name}.bag"
        _odd_bag(bag, data, **kind)
        with pytest.raises(InputError, match=words):
            predict_bag(loc, bag, tmp_path / f"o_{name}", BagOptions(**options), robot="ur10")
    args = ["predict", str(tmp_path / "junk.bag"), "--out", str(tmp_path / "cli")]
    out = subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "not a readable compressed image" in out.stderr.strip().splitlines()[-1]
