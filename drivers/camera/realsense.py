"""``realsense`` backend: pyrealsense2 with a live D435, or playback of a recording.

Depth is aligned to colour (live: the SDK's ``rs.align``), so the frame's intrinsics are the
colour stream's. Playback uses the SDK's playback device of the recording, non-real-time so no
frame is dropped however slowly we read (see :meth:`RealSenseCamera._start_playback` for why not
the pipeline); depth and colour frames are paired by timestamp (``sync_tolerance_s``).

Recordings: librealsense 2.59 writes rosbag2 (``.db3``) files; :func:`record_frames` makes one
from frames with a software device (``rs.software_device`` + ``rs.recorder``). Which extensions
playback accepts is the SDK's business; this module passes the path through.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import Camera, Intrinsics, RGBDFrame, deproject_depth, project_points, resolve_path
from .config import RealSenseConfig
from .errors import CameraError, CameraStreamEnded


class RealSenseCamera(Camera):
    """A live device (``cfg.serial``, or the first one) or a recording (``cfg.playback``)."""

    def __init__(self, cfg: RealSenseConfig, camera2base: np.ndarray):
        super().__init__(camera2base)
        self.cfg = cfg
        self._pipe = None
        self._align = None
        self._player = None
        self._sensors: list = []
        self._queue = None
        self._intr: Intrinsics | None = None
        self._depth2color = None
        self._tol_ms = 1000.0 * cfg.sync_tolerance_s
        self._seen: set = set()
        self._pending_depth: dict = {}
        self._pending_color: dict = {}

    @property
    def is_playback(self) -> bool:
        return bool(self.cfg.playback)

    @property
    def intrinsics(self) -> Intrinsics:
        if self._intr is None:
            raise CameraError("RealSenseCamera: intrinsics are known after start()")
        return self._intr

    def start(self) -> "RealSenseCamera":
        self._seen, self._pending_depth, self._pending_color = set(), {}, {}
        if self.is_playback:
            self._start_playback()
        else:
            self._start_live()
        return super().start()

    def _start_live(self) -> None:
        import pyrealsense2 as rs

        cfg = rs.config()
        if self.cfg.serial:
            cfg.enable_device(self.cfg.serial)
        c = self.cfg
        cfg.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
        cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        pipe = rs.pipeline()
        try:
            profile = pipe.start(cfg)
        except RuntimeError as e:
            raise CameraError(f"cannot start the RealSense device: {e}") from e
        self._intr = _intrinsics(profile.get_stream(rs.stream.color))
        self._pipe = pipe
        self._align = rs.align(rs.stream.color)

    def _start_playback(self) -> None:
        """Play a recording through the SDK's playback device, non-real-time.

        Not ``pipeline.start(config.enable_device_from_file(...))``: with librealsense 2.59 the
        pipeline starts playing in real time before ``set_real_time(False)`` can take effect,
        and its syncer then drops or mis-pairs frames (1-5 of 6 frames lost in 8 of 12 runs of a
        short recording here). The playback device can be set to non-real-time and paused before
        its sensors start, so every recorded frame arrives; frames are paired by timestamp.
        """
        import pyrealsense2 as rs

        path = resolve_path(self.cfg.playback)
        if not path.is_file():
            raise CameraError(f"recording not found: {path}")
        try:
            dev = rs.context().load_device(str(path))
            player = dev.as_playback()
            player.set_real_time(self.cfg.real_time)
            sensors = dev.query_sensors()
            profiles = {}
            for s in sensors:
                for prof in s.get_stream_profiles():
                    if prof.stream_type() in (rs.stream.depth, rs.stream.color):
                        profiles.setdefault(prof.stream_type(), (s, prof))
            if set(profiles) != {rs.stream.depth, rs.stream.color}:
                raise CameraError(f"recording {path} has no depth and colour pair")
            queue = rs.frame_queue(256, keep_frames=True)
            player.pause()
            used = []
            for s, prof in profiles.values():
                s.open(prof)
                s.start(queue)
                used.append(s)
            player.resume()
        except RuntimeError as e:
            raise CameraError(f"cannot play the recording {path}: {e}") from e
        dprof, cprof = profiles[rs.stream.depth][1], profiles[rs.stream.color][1]
        self._intr = _intrinsics(cprof)
        di = _intrinsics(dprof)
        ext = dprof.get_extrinsics_to(cprof)
        r, t = np.reshape(ext.rotation, (3, 3)).T, np.asarray(ext.translation, float)
        # Frames recorded already aligned (same intrinsics, identity extrinsic) are used as
        # they are; others are aligned to colour here.
        if di != self._intr or not (np.allclose(r, np.eye(3)) and np.allclose(t, 0)):
            self._depth2color = (di, r, t)
        self._player, self._sensors, self._queue = player, used, queue

    def _read(self) -> RGBDFrame:
        timeout_ms = int(self.cfg.timeout_s * 1000)
        if self._pipe is not None:
            while True:
                ok, fs = self._pipe.try_wait_for_frames(timeout_ms)
                if not ok:
                    raise CameraError(f"no frame from the RealSense within {self.cfg.timeout_s} s")
                d, c = fs.get_depth_frame(), fs.get_color_frame()
                if d and c and abs(d.get_timestamp() - c.get_timestamp()) <= self._tol_ms:
                    out = self._emit(self._align.process(fs).get_depth_frame(), c)
                    if out is not None:
                        return out
        import pyrealsense2 as rs

        waited = 0
        while True:
            ok, f = self._queue.try_wait_for_frame(100)
            if not ok:
                waited += 100
                # The player stops at the end of the file; the queue is drained by then.
                if self._player.current_status() == rs.playback_status.stopped or waited >= timeout_ms:
                    raise CameraStreamEnded(f"recording {self.cfg.playback} has no more frames "
                                            f"({len(self._seen)} read)")
                continue
            waited = 0
            key = round(f.get_timestamp() / self._tol_ms)
            kind = f.get_profile().stream_type()
            if kind == rs.stream.depth:
                self._pending_depth[key] = f.as_depth_frame()
            elif kind == rs.stream.color:
                self._pending_color[key] = f.as_video_frame()
            for k in sorted(set(self._pending_depth) & set(self._pending_color)):
                out = self._emit(self._pending_depth.pop(k), self._pending_color.pop(k))
                if out is not None:
                    return out

    def _emit(self, d, c) -> RGBDFrame | None:
        """Frame of a depth frame and its colour frame; None for a repeat."""
        import pyrealsense2 as rs

        if d.get_frame_number() in self._seen:
            return None
        self._seen.add(d.get_frame_number())
        depth = np.asanyarray(d.get_data()).astype(np.float32) * np.float32(d.get_units())
        if self._depth2color is not None:
            di, r, t = self._depth2color
            depth = align_depth_to_color(depth, di, self.intrinsics, r, t)
        color = np.array(np.asanyarray(c.get_data()))
        fmt = c.get_profile().format()
        if fmt == rs.format.bgr8:
            color = color[..., ::-1]
        elif fmt != rs.format.rgb8:
            raise CameraError(f"unsupported colour format {fmt}")
        return RGBDFrame(color=np.ascontiguousarray(color), depth=depth, intrinsics=self.intrinsics,
                         timestamp_s=d.get_timestamp() / 1000.0, index=int(d.get_frame_number()))

    def stop(self) -> None:
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError:
                pass
        sensors, self._sensors = self._sensors, []
        for s in sensors:
            try:
                s.stop()
                s.close()
            except RuntimeError:
                pass  # a sensor the end of the recording stopped already
        self._player = self._queue = None
        self._pending_depth, self._pending_color = {}, {}
        super().stop()


def _intrinsics(profile) -> Intrinsics:
    i = profile.as_video_stream_profile().get_intrinsics()
    return Intrinsics(width=i.width, height=i.height, fx=i.fx, fy=i.fy, cx=i.ppx, cy=i.ppy, depth_scale=1000.0)


def align_depth_to_color(depth: np.ndarray, depth_intr: Intrinsics, color_intr: Intrinsics,
                         rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Re-project a depth image [m] onto the colour grid (nearest surface wins).

    ``rotation`` (3, 3) and ``translation`` (3,) [m] map depth-camera points to the colour camera.
    """
    pts, _ = deproject_depth(depth, depth_intr, z_min=0.0)
    pc = pts @ np.asarray(rotation).T + np.asarray(translation)
    pc = pc[pc[:, 2] > 0]
    uv = np.round(project_points(pc, color_intr)).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < color_intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < color_intr.height)
    uv, z = uv[ok], pc[ok, 2]
    out = np.full(color_intr.width * color_intr.height, np.inf)
    np.minimum.at(out, uv[:, 1] * color_intr.width + uv[:, 0], z)
    out[~np.isfinite(out)] = 0.0
    return out.reshape(color_intr.height, color_intr.width).astype(np.float32)


def record_frames(path: str | Path, frames: list[RGBDFrame], fps: int = 30) -> Path:
    """Write aligned RGB-D frames to a RealSense recording with a software device.

    Depth is stored as z16 at 1 mm units, colour as rgb8, both with the frames' intrinsics and an
    identity depth-to-colour extrinsic (the frames are aligned already). The file is written
    under a temporary name and renamed when the recorder has closed it.
    """
    import pyrealsense2 as rs

    if not frames:
        raise CameraError("record_frames: no frames to record")
    path = Path(path)
    intr = frames[0].intrinsics
    if any(f.intrinsics != intr for f in frames):
        raise CameraError("record_frames: all frames must share one set of intrinsics")
    w, h = intr.width, intr.height
    ri = rs.intrinsics()
    ri.width, ri.height, ri.fx, ri.fy, ri.ppx, ri.ppy = w, h, intr.fx, intr.fy, intr.cx, intr.cy
    ri.model, ri.coeffs = rs.distortion.none, [0.0] * 5

    dev = rs.software_device()
    dsens, csens = dev.add_sensor("Depth"), dev.add_sensor("Color")

    def stream(kind, uid, bpp, fmt):
        s = rs.video_stream()
        s.type, s.index, s.uid, s.width, s.height, s.fps, s.bpp, s.fmt, s.intrinsics = kind, 0, uid, w, h, fps, bpp, fmt, ri
        return s

    dprof = dsens.add_video_stream(stream(rs.stream.depth, 0, 2, rs.format.z16))
    cprof = csens.add_video_stream(stream(rs.stream.color, 1, 3, rs.format.rgb8))
    dsens.add_read_only_option(rs.option.depth_units, 0.001)
    ext = rs.extrinsics()  # default-constructed: all-zero rotation, which makes rs.align drop all
    ext.rotation, ext.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
    dprof.register_extrinsics_to(cprof, ext)
    dev.create_matcher(rs.matchers.dlr_c)
    tmp = path.with_name(path.stem + ".part" + path.suffix)
    rec = rs.recorder(str(tmp), dev)
    try:
        sync = rs.syncer()
        dsens.open(dprof)
        csens.open(cprof)
        dsens.start(sync)
        csens.start(sync)
        for i, fr in enumerate(frames):
            ts = 1000.0 * i / fps
            depth = np.clip(np.round(fr.depth * 1000.0), 0, 65535).astype(np.uint16)
            for sens, prof, data, bpp in ((dsens, dprof, depth, 2), (csens, cprof, np.ascontiguousarray(fr.color), 3)):
                vf = rs.software_video_frame()
                vf.pixels, vf.bpp, vf.stride = data, bpp, w * bpp
                vf.timestamp, vf.domain, vf.frame_number = ts, rs.timestamp_domain.hardware_clock, i
                vf.profile = prof.as_video_stream_profile()
                if sens is dsens:
                    vf.depth_units = 0.001
                sens.on_video_frame(vf)
        for s in (dsens, csens):
            s.stop()
            s.close()
        rec.pause()
        rec = None  # the recorder writes the file's index when it is destroyed
    except BaseException:
        rec = None
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)
    return path
