"""GoPro MP4 telemetry (GPMF) in: the IMU on the video clock, and what the
camera says about itself.

telemetry-parser reads the GPMF payloads (values, SCAL, the MTRX axis remap,
STMP); PyAV reads the MP4 sample table of the "GoPro MET" track, which holds
each payload's time. telemetry-parser's own ``normalized_imu()`` timestamps
are not used: on HERO5 they give the accelerometer the gyro's times (up to
0.7 s off), and on STMP cameras they start at the first IMU sample instead of
the first video frame. Instead (GoPro's gpmf-parser, ``GetGPMFSampleRate``):

- with STMP (HERO8 and later, MAX): each payload's STMP is the time of its
  first sample; the samples are spread evenly up to the next payload's; the
  STMP of the first payload's exposure stream (SHUT) is video time zero;
- without STMP (HERO5-7): the least-squares line through each payload's end
  time against the samples counted so far.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import FormatError
from .imu import ImuData, ImuStream, gpmf_linear_timing, gpmf_stmp_times
from .progress import ProgressFn, no_progress

STREAMS = {"ACCL": "Accelerometer", "GYRO": "Gyroscope"}


@dataclass
class GoproTelemetry:
    imu: ImuData  # on the video clock: t = 0 at the first video frame
    camera: str
    serial: str | None
    start_time: _dt.datetime | None  # the MP4 creation date with the timecode's time of day, as UMI computes it
    fps: float
    timing: str  # "stmp" or "linear fit"
    #: each stream's MTRX (identity when the camera has none)
    matrices: dict = field(default_factory=dict)

    def _streams(self) -> dict[str, ImuStream]:
        return {"ACCL": self.imu.accel, "GYRO": self.imu.gyro}

    @property
    def rates_hz(self) -> dict[str, float]:
        """The measured rate of each stream."""
        return {k: s.rate_hz for k, s in self._streams().items()}

    @property
    def n_samples(self) -> dict[str, int]:
        return {k: len(s.t_s) for k, s in self._streams().items()}

    def umi_axes(self) -> ImuData:
        """The values in the axis order of UMI's imu_data.json: gopro-telemetry
        (which UMI's extractor, OpenImuCameraCalibrator's
        extract_metadata_single.js, runs) applies MTRX transposed, so its
        values are (M^T)^2 times GoPro's parser's: the same where MTRX is
        symmetric or absent (HERO5), x and y negated on the MAX."""
        def conv(s: ImuStream, M: np.ndarray) -> ImuStream:
            return ImuStream(s.t_s, s.values @ (M.T @ M.T).T)

        eye = np.eye(3)
        return ImuData(accel=conv(self.imu.accel, self.matrices.get("ACCL", eye)), gyro=conv(self.imu.gyro, self.matrices.get("GYRO", eye)))


def orientation_matrix(orin: str, orio: str) -> np.ndarray:
    """MTRX from ORIN (the axis each stored channel holds; lower case:
    negated) and ORIO (the output's axes), as GoPro's parser builds it when a
    camera gives the two strings but no MTRX."""
    if sorted(orin.upper()) != sorted(orio.upper()) or len(orin) != 3:
        raise FormatError(f"GPMF: ORIN '{orin}' and ORIO '{orio}' are not two orders of the same three axes")
    M = np.zeros((3, 3))
    for i, out_axis in enumerate(orio.upper()):
        j = orin.upper().index(out_axis)
        M[i, j] = -1.0 if orin[j].islower() else 1.0
    return M


def _met_packets(path: Path) -> tuple[np.ndarray, np.ndarray, float, dict, dict]:
    """(payload start s, payload end s, video fps, container metadata, video stream metadata)."""
    import av

    try:
        c = av.open(str(path))
    except (av.error.FileNotFoundError, FileNotFoundError):
        raise FormatError(f"{path}: file not found") from None
    except av.error.InvalidDataError:
        raise FormatError(f"{path}: not a readable MP4") from None
    with c:
        met = [s for s in c.streams if s.type == "data" and s.metadata.get("handler_name", "").strip() == "GoPro MET"]
        if not met:
            raise FormatError(f"{path}: no 'GoPro MET' track (GPMF telemetry) found; expected a GoPro MP4 with its telemetry")
        s = met[0]
        tb = float(s.time_base)
        pk = [(p.pts, p.duration) for p in c.demux(s) if p.pts is not None and p.size > 0]
        v = c.streams.video[0] if c.streams.video else None
        fps = float(v.average_rate) if v is not None and v.average_rate else float("nan")
        meta, vmeta = dict(c.metadata), dict(v.metadata) if v is not None else {}
    a = np.array(pk, float)
    return a[:, 0] * tb, (a[:, 0] + a[:, 1]) * tb, fps, meta, vmeta


def start_time(meta: dict, vmeta: dict, fps: float) -> _dt.datetime | None:
    """UMI's start time: the creation date, with the time of day from the
    timecode track (HH:MM:SS:FF, the frames at the video's rate) when there is one."""
    created = meta.get("creation_time") or vmeta.get("creation_time")
    if not created:
        return None
    d = _dt.datetime.fromisoformat(created.replace("Z", "+00:00"))
    tc = vmeta.get("timecode")
    if tc:
        hh, mm, ss, ff = (int(x) for x in tc.replace(";", ":").split(":")[:4])
        d = d.replace(hour=hh, minute=mm, second=ss, microsecond=0) + _dt.timedelta(seconds=ff / fps if fps > 0 else 0.0)
    return d


def read_gopro_telemetry(path: str | Path) -> GoproTelemetry:
    """The accelerometer and gyroscope of a GoPro MP4 on its video clock, scaled
    (SCAL) and remapped (MTRX) as GoPro's own parser gives them."""
    import telemetry_parser

    path = Path(path)
    if path.suffix.lower() == ".gpmf":
        return _read_raw(path)
    t_in, t_out, fps, meta, vmeta = _met_packets(path)
    try:
        parser = telemetry_parser.Parser(str(path))
        entries = parser.telemetry()
    except Exception as e:  # the Rust parser raises plain exceptions
        raise FormatError(f"{path}: telemetry-parser could not read the GPMF track ({e})") from None
    payloads = [e for e in entries if any(k in e for k in STREAMS.values())]
    if len(payloads) != len(t_in):
        raise FormatError(f"{path}: {len(payloads)} GPMF payloads with IMU data but {len(t_in)} 'GoPro MET' samples in the MP4")
    serial = next((str(e["Default"].get("0x4341534e")) for e in entries if "Default" in e and "0x4341534e" in e["Default"]), None)
    streams, mats, timing = {}, {}, "linear fit"
    base = None
    for key, name in STREAMS.items():
        vals, counts, stmp = [], [], []
        for p in payloads:
            d = p.get(name)
            if not d or not d.get("Data"):
                counts.append(0)
                stmp.append(np.nan)
                continue
            raw = np.array([[s["x"], s["y"], s["z"]] for s in d["Data"]], float)
            scale = d.get("Scale", 1)
            v = raw / np.asarray(scale, float)
            M = None
            if d.get("Matrix"):
                M = np.asarray(d["Matrix"][0], float).reshape(3, 3)
            elif d.get("OrientationIn") and d.get("OrientationOut"):
                M = orientation_matrix(d["OrientationIn"], d["OrientationOut"])
            if M is not None:
                v = v @ M.T  # MTRX: camera axes from sensor axes, as gpmf-parser applies it
                mats.setdefault(key, M)
            vals.append(v)
            counts.append(len(raw))
            stmp.append(d["TimestampUs"] * 1e-6 if "TimestampUs" in d else np.nan)
        counts, stmp = np.array(counts), np.array(stmp)
        if counts.sum() == 0:
            raise FormatError(f"{path}: the GPMF track has no {key} ({name}) samples")
        has = counts > 0
        if np.isfinite(stmp[has]).all() and has.sum() > 1:
            timing = "stmp"
            if base is None:
                # video time zero: the STMP of the first payload's exposure (SHUT) stream
                shut = payloads[0].get("Exposure", {}).get("TimestampUs")
                base = shut * 1e-6 if shut is not None else stmp[has][0]
            t = gpmf_stmp_times(counts[has], stmp[has]) - base
        else:
            first, rate = gpmf_linear_timing(counts[has], t_out[has])
            t = first + np.arange(int(counts.sum())) / rate
        streams[key] = ImuStream(t, np.concatenate(vals))
    maker, model = str(parser.camera or ""), str(parser.model or "")
    camera = model if model.startswith(maker) else f"{maker} {model}".strip()
    return GoproTelemetry(ImuData(accel=streams["ACCL"], gyro=streams["GYRO"]), camera,
                          serial, start_time(meta, vmeta, fps), fps, timing, mats)


def run_imu(video: str | Path, out_json: str | Path | None = None, out_csv: str | Path | None = None,
            axes: str = "umi", progress: ProgressFn = no_progress) -> GoproTelemetry:
    """``agrumi imu``: the GoPro's IMU to UMI's ``imu_data.json`` (and optionally
    a CSV of t,wx,wy,wz,ax,ay,az at the gyro's instants, the accelerometer
    interpolated there: the format ``agrumi fuse`` reads). ``axes`` "umi"
    writes UMI's axis order (what its ORB-SLAM3 settings and T_imu_cam
    assume), "gpmf" GoPro's parser's."""
    if axes not in ("umi", "gpmf"):
        raise FormatError(f"--axes: '{axes}' is not one of umi, gpmf")
    from . import io

    for target, what in ((out_json, "IMU JSON"), (out_csv, "IMU CSV")):
        if target is not None:
            io.check_can_write(target, what)  # before the telemetry is read, not after

    video = Path(video)
    for p in (out_json, out_csv):
        if p is not None and Path(p).resolve() == video.resolve():
            raise FormatError(f"{p}: the output would overwrite the video; choose another path")
    progress("imu", 0, 2)
    g = read_gopro_telemetry(video)
    progress("imu", 1, 2)
    start = g.start_time or _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)
    data = g.umi_axes() if axes == "umi" else g.imu
    if out_json is not None:
        io.write_imu_json(out_json, data, g.fps, start, device=g.camera)
    if out_csv is not None:
        gy, ac = data.gyro, data.accel
        acc = np.stack([np.interp(gy.t_s, ac.t_s, ac.values[:, j]) for j in range(3)], axis=1)
        io.write_csv(out_csv, io.IMU_CSV_COLUMNS, np.column_stack([gy.t_s, gy.values, acc]))
    progress("imu", 2, 2)
    return g


# -- a raw GPMF stream (no MP4 around it) ---------------------------------------------------
# telemetry-parser reads GPMF only inside an MP4, so the KLV layout (GoPro's
# GPMF spec: 4-byte key, type char, struct size, big-endian repeat, data padded
# to 4 bytes, type 0 = nested) is read here for the few keys the IMU needs.
_GPMF_NUMERIC = {"b": ">i1", "B": ">u1", "s": ">i2", "S": ">u2", "l": ">i4", "L": ">u4", "f": ">f4", "d": ">f8",
                 "j": ">i8", "J": ">u8"}


def _klv(buf: bytes, start: int, end: int):
    """(key, type, struct size, repeat, data start) of each KLV in buf[start:end]."""
    k = start
    while k + 8 <= end:
        key = buf[k:k + 4].decode("latin-1")
        typ, size, rep = chr(buf[k + 4]), buf[k + 5], int.from_bytes(buf[k + 6:k + 8], "big")
        n = size * rep
        yield key, typ, size, rep, k + 8
        k += 8 + ((n + 3) & ~3)


def _numbers(buf: bytes, typ: str, size: int, rep: int, at: int) -> np.ndarray:
    dt = np.dtype(_GPMF_NUMERIC[typ])
    return np.frombuffer(buf, dt, count=size * rep // dt.itemsize, offset=at).astype(float).reshape(rep, -1)


def parse_gpmf(buf: bytes, source: str = "GPMF") -> list[dict]:
    """The ACCL and GYRO streams of each DEVC payload in a raw GPMF stream:
    [{"ACCL": {"stmp_us", "tsmp", "name", "temperature", "values" (n,3)
    scaled by SCAL}, "GYRO": {...}}, ...], in stored axis order."""
    payloads = []
    for key, typ, size, rep, at in _klv(buf, 0, len(buf)):
        if key != "DEVC" or typ != "\0":
            raise FormatError(f"{source}: byte {at - 8}: expected a DEVC payload, found {key!r}")
        found = {}
        for skey, styp, ssize, srep, sat in _klv(buf, at, at + size * rep):
            if skey != "STRM":
                continue
            fields, data = {}, None
            for fkey, ftyp, fsize, frep, fat in _klv(buf, sat, sat + ssize * srep):
                if fkey in ("ACCL", "GYRO") and ftyp in _GPMF_NUMERIC:
                    data = (fkey, _numbers(buf, ftyp, fsize, frep, fat))
                elif fkey == "STNM":
                    fields["name"] = buf[fat:fat + fsize * frep].split(b"\0")[0].decode("latin-1")
                elif fkey in ("STMP", "TSMP", "SCAL", "TMPC") and ftyp in _GPMF_NUMERIC:
                    fields[fkey] = _numbers(buf, ftyp, fsize, frep, fat).ravel()
            if data is not None:
                fourcc, raw = data
                scal = fields.get("SCAL", np.ones(1))
                found[fourcc] = {"stmp_us": int(fields["STMP"][0]) if "STMP" in fields else None,
                                 "tsmp": int(fields["TSMP"][0]) if "TSMP" in fields else None,
                                 "name": fields.get("name", fourcc),
                                 "temperature": float(fields["TMPC"][0]) if "TMPC" in fields else None,
                                 "values": raw / (scal if len(scal) == raw.shape[1] else scal[0])}
        payloads.append(found)
    return payloads


def _read_raw(path: Path) -> GoproTelemetry:
    """A raw GPMF stream: times from STMP, t = 0 at the first payload's STMP (no
    video to tie it to); values in the stored axis order (ORIN is not applied)."""
    try:
        buf = path.read_bytes()
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    payloads = parse_gpmf(buf, str(path))
    streams = {}
    for key, name in STREAMS.items():
        ps = [p[key] for p in payloads if key in p]
        if len(ps) < 2 or any(p["stmp_us"] is None for p in ps):
            raise FormatError(f"{path}: {key} needs STMP timestamps in at least two payloads")
        counts = np.array([len(p["values"]) for p in ps])
        stmp = np.array([p["stmp_us"] for p in ps], float) * 1e-6
        t = gpmf_stmp_times(counts, stmp) - stmp[0]
        streams[key] = ImuStream(t, np.concatenate([p["values"] for p in ps]))
    return GoproTelemetry(ImuData(accel=streams["ACCL"], gyro=streams["GYRO"]), "GoPro (raw GPMF)", None, None,
                          float("nan"), "stmp")
