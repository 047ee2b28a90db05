"""Byte-level stand-ins for the car's serial devices, shared by the robot tests: a pseudo-terminal
whose far end the test reads with arrival times, and a fake bridge board speaking the line protocol."""

from __future__ import annotations

import os
import threading
import time
import tty

import numpy as np

from crowdpilot.robot.bridge import frame

NEUTRAL_Q = 6000  # 1500 us in quarter-microseconds


class PtyLine:
    """A pseudo-terminal: a driver opens ``port``; every chunk of bytes it writes is kept with the
    time (time.monotonic) it arrived at the far end (``chunks``). As a Maestro would, it answers each
    Get Errors (0xA1) with no errors, until ``silent`` is set (a Maestro that stopped answering)."""

    def __init__(self):
        self.silent = threading.Event()
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        self._slave = slave  # held open, so the line stays up while the driver reopens it
        self.chunks: list[tuple[float, bytes]] = []
        self._lock = threading.Lock()
        self._stop = False
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        while not self._stop:
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            if not data:
                return
            with self._lock:
                self.chunks.append((time.monotonic(), data))
            self.received(data)

    def received(self, data: bytes) -> None:
        """What to do with the bytes: a Maestro's answers (a subclass's own device overrides it).
        A byte of 0x80 and above is a command's first (the data bytes are 7-bit)."""
        if not self.silent.is_set():
            for _ in range(data.count(0xA1)):
                os.write(self.master, b"\x00\x00")

    def data(self) -> bytes:
        with self._lock:
            return b"".join(c for _, c in self.chunks)

    def maestro_targets(self) -> list[tuple[float, int, int]]:
        """The Set Target commands received: (arrival time, channel, quarter-us), in order."""
        with self._lock:
            chunks = list(self.chunks)
        out, buf, t_of = [], b"", []
        for t, c in chunks:
            buf += c
            t_of += [t] * len(c)
        i = 0
        while i + 4 <= len(buf) or (i < len(buf) and buf[i] == 0xA1):
            if buf[i] == 0xA1:  # Get Errors: the link's health, no target
                i += 1
                continue
            assert buf[i] == 0x84, f"byte {i}: {buf[i]:#x} is no Set Target"
            out.append((t_of[i + 3], buf[i + 1], buf[i + 2] | buf[i + 3] << 7))
            i += 4
        return out

    def wait(self, predicate, what: str, timeout_s: float = 3.0) -> None:
        end = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < end, f"timed out waiting for {what}"
            time.sleep(0.002)

    def close(self) -> None:
        self._stop = True
        for fd in (self._slave, self.master):
            try:
                os.close(fd)
            except OSError:
                pass


class FakeBoard(PtyLine):
    """The bridge's side of the line protocol, as far as the watchdog and the calibration need it:
    an ``R`` report every 20 ms of the receiver's pulses ``rc`` (settable; mode auto) until
    :meth:`mute`, the status line in answer to ``Q``; the host's lines are kept with their arrival
    times (``lines``)."""

    def __init__(self, period_s: float = 0.02, rc=(1500, 1500, 1900), mode: str = "A"):
        self.lines: list[tuple[float, bytes]] = []
        self._partial = b""
        super().__init__()
        self.period_s, self.rc, self.mode = period_s, rc, mode
        self.muted = threading.Event()
        self.last_report_s: float | None = None
        threading.Thread(target=self._report, daemon=True).start()

    def received(self, data: bytes) -> None:
        now = time.monotonic()
        self._partial += data
        while b"\n" in self._partial:
            line, self._partial = self._partial.split(b"\n", 1)
            self.lines.append((now, line + b"\n"))
            if line.startswith(b"Q*"):  # the status line: protocol 1, the default limits and timeouts
                os.write(self.master, frame("S,1,1000,1500,2000,1000,1500,2000,1750,0,200,200,100,0,0,0,0,0"))

    def _report(self) -> None:
        while not self._stop and not self.muted.is_set():
            s, t, m = self.rc
            try:
                os.write(self.master, frame(f"R,{self.mode},{s},{t},{m},1500,1500,00,0"))
            except OSError:
                return
            self.last_report_s = time.monotonic()
            time.sleep(self.period_s)

    def mute(self) -> float:
        """Stop reporting; returns the time of the last report written."""
        self.muted.set()
        time.sleep(self.period_s * 1.5)
        return self.last_report_s


def synthetic_image(seed: int, index: int, width: int, height: int) -> np.ndarray:
    """Frame ``index`` of synthetic camera ``seed``: deterministic RGB bytes (seeded noise)."""
    return np.random.default_rng([seed, index]).integers(0, 256, (height, width, 3), dtype=np.uint8)


class SyntheticCapture:
    """A camera backend (robot.cameras.Capture) with known timestamps: frame k is due at
    ``start_s + offset_s + k / fps`` on time.monotonic, ``read()`` waits for it and returns
    :func:`synthetic_image` stamped exactly then; after ``frames`` frames it is unplugged."""

    def __init__(self, name: str, seed: int, start_s: float, offset_s: float = 0.0, fps: float = 30.0,
                 frames: int | None = None, width: int = 32, height: int = 24):
        self.name, self.seed, self.start_s, self.offset_s, self.fps = name, seed, start_s, offset_s, fps
        self.frames, self.width, self.height = frames, width, height
        self.index = 0
        self.closed = False

    def due_s(self, index: int) -> float:
        return self.start_s + self.offset_s + index / self.fps

    def read(self):
        from crowdpilot.robot.cameras import CameraError

        if self.frames is not None and self.index >= self.frames:
            raise CameraError(f"camera {self.name}: unplugged")
        due = self.due_s(self.index)
        time.sleep(max(0.0, due - time.monotonic()))
        image = synthetic_image(self.seed, self.index, self.width, self.height)
        self.index += 1
        return image, due

    def close(self) -> None:
        self.closed = True


def tiny_onnx_policy(path, width: int = 32, height: int = 24, steer_bin: int = 10, speed_bin: int = 4,
                     nan: bool = False):
    """A small ONNX policy in the export's form (uint8 frames (B, H, W, 3) in; meta, steer, speed
    probabilities out; the crowdpilot config in its metadata), built with onnx's helpers instead of
    PyTorch: it prefers sub-task 0 and ``steer_bin`` / ``speed_bin`` of the default bins (straight
    at 1 m/s), nudged by the frame's mean; ``nan``: every probability NaN (a broken policy)."""
    import dataclasses
    import json

    import onnx
    from onnx import TensorProto, helper

    from crowdpilot.policy.actions import ActionBins
    from crowdpilot.policy.onnx import METADATA_KEY

    bins = ActionBins()
    ns, nv = bins.n_steer, bins.n_speed

    def const(name, values, dims):
        return helper.make_tensor(name, TensorProto.FLOAT, dims, np.asarray(values, np.float32).ravel().tolist())

    def bias(n, peak):
        b = np.zeros((4, n), np.float32)
        b[:, peak] = 6.0
        return b.ravel() * (np.nan if nan else 1.0)

    meta_b = np.array([3.0, 0, 0, 0], np.float32) * (np.nan if nan else 1.0)
    nodes = [helper.make_node("Cast", ["frames"], ["f"], to=TensorProto.FLOAT),
             helper.make_node("ReduceMean", ["f"], ["m"], axes=[1, 2, 3], keepdims=0),
             helper.make_node("Unsqueeze", ["m", "ax1"], ["m1"])]
    inits = [helper.make_tensor("ax1", TensorProto.INT64, [1], [1])]
    heads = (("meta", 4, meta_b), ("steer", 4 * ns, bias(ns, steer_bin)), ("speed", 4 * nv, bias(nv, speed_bin)))
    for name, n, b in heads:
        inits += [const(f"{name}_w", np.full(n, 1e-3), [1, n]), const(f"{name}_b", b, [n])]
        nodes += [helper.make_node("MatMul", ["m1", f"{name}_w"], [f"{name}_z"]),
                  helper.make_node("Add", [f"{name}_z", f"{name}_b"], [f"{name}_l"])]
        if name == "meta":
            nodes.append(helper.make_node("Softmax", ["meta_l"], ["meta"], axis=-1))
        else:
            width_n = ns if name == "steer" else nv
            inits.append(helper.make_tensor(f"{name}_shape", TensorProto.INT64, [3], [-1, 4, width_n]))
            nodes += [helper.make_node("Reshape", [f"{name}_l", f"{name}_shape"], [f"{name}_r"]),
                      helper.make_node("Softmax", [f"{name}_r"], [name], axis=-1)]
    graph = helper.make_graph(
        nodes, "tiny", [helper.make_tensor_value_info("frames", TensorProto.UINT8, ["batch", height, width, 3])],
        [helper.make_tensor_value_info("meta", TensorProto.FLOAT, ["batch", 4]),
         helper.make_tensor_value_info("steer", TensorProto.FLOAT, ["batch", 4, ns]),
         helper.make_tensor_value_info("speed", TensorProto.FLOAT, ["batch", 4, nv])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    entry = model.metadata_props.add()
    entry.key = METADATA_KEY
    entry.value = json.dumps({"bins": dataclasses.asdict(bins), "image_height": height, "image_width": width,
                              "motion_gap": 0})
    onnx.save(model, str(path))
    return path
