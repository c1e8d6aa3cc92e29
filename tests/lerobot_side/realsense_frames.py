"""Run with the python of ``.venv-lerobot`` (it holds pyrealsense2, LeRobot's RealSense extra): pointact's
``RealSenseSource.read`` on frames made by pyrealsense2 itself.

Usage: ``realsense_frames.py OUT.npz``. A pyrealsense2 ``software_device`` with a depth sensor (z16,
``depth_units`` 0.0001 m as a D405 reports, 0.001 m as a D435) and a colour sensor (rgb8) emits one
frame pair; pyrealsense2's syncer pairs them and its ``align`` maps depth to colour, exactly what
``RealSenseSource.read`` gets from a device's pipeline. The source is built around that pipeline
(its device start needs hardware) and ``read()`` runs unchanged. Writes the raw frames and what
``read()`` returned, per depth unit.
"""

import sys
from types import SimpleNamespace

import numpy as np
import pyrealsense2 as rs

from pointact.envs.cameras import RealSenseConfig, RealSenseSource
from pointact.geometry import make_intrinsics

W, H = 8, 6


def _intrinsics():
    intr = rs.intrinsics()
    intr.width, intr.height, intr.ppx, intr.ppy, intr.fx, intr.fy = W, H, 3.5, 2.5, 5.0, 5.0
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    return intr


def frameset(depth_raw: np.ndarray, color: np.ndarray, depth_units_m: float, timestamp_ms: float):
    """A synchronised depth + colour frameset from a software device, as a D4xx pipeline delivers it."""
    dev = rs.software_device()
    depth_sensor, color_sensor = dev.add_sensor("Depth"), dev.add_sensor("Color")
    profiles = []
    for sensor, stream, fmt, bpp, uid in ((depth_sensor, rs.stream.depth, rs.format.z16, 2, 0),
                                          (color_sensor, rs.stream.color, rs.format.rgb8, 3, 1)):
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = stream, 0, uid, W, H, 30, bpp, fmt
        vs.intrinsics = _intrinsics()
        profiles.append(sensor.add_video_stream(vs))
    depth_sensor.add_read_only_option(rs.option.depth_units, depth_units_m)
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    profiles[0].register_extrinsics_to(profiles[1], identity)
    dev.create_matcher(rs.matchers.dlr_c)
    sync = rs.syncer()
    for sensor, profile in zip((depth_sensor, color_sensor), profiles):
        sensor.open(profile)
        sensor.start(sync)
    for i in range(10):  # the syncer pairs frames of equal timestamps once both streams are running
        for sensor, arr, profile, bpp in ((depth_sensor, depth_raw, profiles[0], 2), (color_sensor, color, profiles[1], 3)):
            f = rs.software_video_frame()
            f.pixels, f.timestamp, f.domain = arr.tobytes(), timestamp_ms + 33.3 * i, rs.timestamp_domain.hardware_clock
            f.frame_number, f.profile, f.stride, f.bpp = i, profile.as_video_stream_profile(), W * bpp, bpp
            sensor.on_video_frame(f)
        ok, frames = sync.try_wait_for_frames(500)
        if ok and frames.size() == 2:
            return frames, (dev, depth_sensor, color_sensor, sync)
    raise RuntimeError("pyrealsense2's syncer paired no depth + colour frames")


def main():
    rng = np.random.default_rng(0)
    depth_raw = rng.integers(0, 20000, (H, W), dtype=np.uint16)
    depth_raw[0, :3] = 0  # no reading
    color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    out = {"depth_raw": depth_raw, "color": color}
    for units in (0.0001, 0.001):
        frames, keep = frameset(depth_raw, color, units, 1000.0)
        source = RealSenseSource.__new__(RealSenseSource)
        source.cfg = RealSenseConfig(name="front", calibration_file="unused.json", timeout_ms=500)
        source.cameras, source._closed, source._rs = ("front",), True, rs
        source.T_world_cam = np.eye(4, dtype=np.float32)
        source.K_cam = make_intrinsics(5.0, 5.0, 3.5, 2.5)
        source.depth_scale_m = float(frames.get_depth_frame().get_units())  # as the device's first_depth_sensor
        source._align = rs.align(rs.stream.color)
        source._pipeline = SimpleNamespace(wait_for_frames=lambda timeout_ms, frames=frames: frames)
        obs = source.read()
        out[f"depth_m_{units}"] = obs["depths"]["front"]
        out[f"image_{units}"] = obs["images"]["front"]
        out[f"timestamp_s_{units}"] = np.array(obs["timestamp_s"])
        out[f"scale_{units}"] = np.array(source.depth_scale_m)
        del keep
    np.savez(sys.argv[1], **out)


if __name__ == "__main__":
    main()
