"""A hostile peer on an open bus, written without convoy's code: raw zenoh-python and msgpack,
from the wire spec (docs/wire.md) alone. Run as its own process by test_hostile_peer.py.

Modes (each runs until ``--duration`` s have passed or, for ``replay``, its work is done):

* ``forge-ack``: answers every Path on ``robot/<id>/path`` with a Status claiming role
  ``leader``, ``tracking``, that path's ``path_id`` accepted, under the leader's own ``source``
  and an epoch of its own; and claims ``tracking`` 20 times a second in between.
* ``replay``: takes one genuine EncoderFeedback payload off ``robot/<id>/encoder``, puts the very
  bytes back 0.2 s later and five more times after, then floods the key with that feedback
  under 2,000 made-up epochs and sources; prints ``replayed N flooded M`` and exits.
* ``flood-ids``: Statuses (role ``leader``, ``tracking``) and Poses for ``--ids`` made-up ids,
  and a Path for one in ten, round and round, as fast as it can.

It says ``ready`` on stdout once its subscriptions are declared.
"""

from __future__ import annotations

import argparse
import random
import threading
import time
from typing import Any

import msgpack
import zenoh


def _envelope(schema: str, version: int, source: str, epoch: int, seq: int, body: Any) -> bytes:
    out: bytes = msgpack.packb(
        {"schema": schema, "v": version, "h": [source, epoch, seq, time.time_ns()], "b": body}
    )
    return out


def _status(path_id: int) -> dict[str, Any]:
    return {
        "tracking_error": 0.0,
        "robot_time": 0.0,
        "wheel_envelope": 0.0,
        "path_id": path_id,
        "role": "leader",
        "state": "tracking",
        "follows": None,
        "rejected": {},
        "detail": "path accepted",
        "latches": [],
        "path_refused": False,
    }


def _pose(n: int) -> dict[str, Any]:
    t = 0.02 * n
    return {
        "x": 0.001 * (n % 1000),
        "y": 0.0,
        "theta": 0.0,
        "v": 0.2,
        "w": 0.0,
        "quality": 1.0,
        "arc_length": 0.0,
        "robot_time": t,
        "step": n,
    }


def _config(connect: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", f'["{connect}"]')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("mode", choices=["forge-ack", "replay", "flood-ids"])
    p.add_argument("--connect", required=True)
    p.add_argument("--fleet", required=True)
    p.add_argument("--id", default="L")
    p.add_argument("--ids", type=int, default=3000)
    p.add_argument("--duration", type=float, default=60.0)
    a = p.parse_args()
    base = f"convoy/v1/{a.fleet}"
    epoch = random.getrandbits(63)
    end = time.monotonic() + a.duration
    with zenoh.open(_config(a.connect)) as session:
        if a.mode == "forge-ack":
            status_key = f"{base}/robot/{a.id}/status"
            pub = session.declare_publisher(status_key)
            lock = threading.Lock()
            seq = [0]

            def put(path_id: int) -> None:
                with lock:
                    seq[0] += 1
                    pub.put(_envelope("convoy/status", 2, a.id, epoch, seq[0], _status(path_id)))

            heard = [-1]

            def on_path(sample: zenoh.Sample) -> None:
                try:
                    msg = msgpack.unpackb(sample.payload.to_bytes())
                    heard[0] = int(msg["b"]["path_id"])
                except (ValueError, KeyError, TypeError):
                    return
                put(heard[0])

            sub = session.declare_subscriber(f"{base}/robot/{a.id}/path", on_path)
            print("ready", flush=True)
            while time.monotonic() < end:
                put(heard[0])
                time.sleep(0.05)  # the forger's own pace, 20 Hz
            del sub
        elif a.mode == "replay":
            got: list[bytes] = []
            ready = threading.Event()

            def on_encoder(sample: zenoh.Sample) -> None:
                if not got:
                    got.append(sample.payload.to_bytes())
                    ready.set()

            sub = session.declare_subscriber(f"{base}/robot/{a.id}/encoder", on_encoder)
            print("ready", flush=True)
            if not ready.wait(a.duration):
                print("no encoder feedback heard", flush=True)
                return
            del sub
            key = f"{base}/robot/{a.id}/encoder"
            pub = session.declare_publisher(key)
            replayed = 0
            for _ in range(6):
                time.sleep(0.2)  # the replay's delay after the genuine payload
                pub.put(got[0])
                replayed += 1
            genuine = msgpack.unpackb(got[0])
            flooded = 0
            for k in range(2000):
                h = genuine["h"]
                source = h[0] if k % 2 else f"stranger{k % 7}"
                body = dict(genuine["b"], step=k, robot_time=0.01 * k)
                pub.put(_envelope(genuine["schema"], genuine["v"], source, k + 1, k + 1, body))
                flooded += 1
            print(f"replayed {replayed} flooded {flooded}", flush=True)
        else:
            print("ready", flush=True)
            n = 0
            while time.monotonic() < end:
                for i in range(a.ids):
                    n += 1
                    rid = f"X{i}"
                    session.put(
                        f"{base}/robot/{rid}/status",
                        _envelope("convoy/status", 2, rid, epoch, n, _status(7)),
                    )
                    session.put(
                        f"{base}/robot/{rid}/pose",
                        _envelope("convoy/pose", 1, rid, epoch, n, _pose(n)),
                    )
                    if i % 10 == 0:
                        body = {
                            "size": 3.0,
                            "speed": 0.2,
                            "start_x": 0.0,
                            "start_y": 0.0,
                            "start_theta": 0.0,
                            "path_id": 7,
                            "repetitions": 1,
                            "shape": "line",
                            "controller": None,
                            "points": [],
                        }
                        session.put(
                            f"{base}/robot/{rid}/path",
                            _envelope("convoy/path", 2, rid, epoch, n, body),
                        )


if __name__ == "__main__":
    main()
