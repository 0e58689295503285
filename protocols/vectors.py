"""Write the shared test vectors under protocols/vectors/ from the schemas.

The Python tests and the Unity package's C# tests read the same files, so the two
sides cannot drift apart. Regenerate with `python -m protocols.vectors`; a test
regenerates them in memory and compares byte for byte.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from protocols.clock import best_estimate, clock_sample
from protocols.codec import INT64_MAX, INT64_MIN, MAX_MESSAGE_BYTES, PROTOCOL_VERSION, Message, encode_message
from protocols.frames import position_to_unity, quaternion_to_unity
from protocols.schema import message_types

VECTOR_DIR = Path(__file__).with_name("vectors")


def _dump(obj: object) -> str:
    return json.dumps(obj, indent=1, sort_keys=True, ensure_ascii=True) + "\n"


def message_vectors() -> dict:
    valid = []
    seq = 0
    for name, mt in message_types().items():
        for example in mt.examples:
            msg = Message(name, PROTOCOL_VERSION, seq, 1_000_000_000 + seq, example)
            valid.append({"type": name, "wire": encode_message(msg).decode("utf-8")})
            seq += 1
    first = json.loads(valid[0]["wire"])

    def wire(obj: dict) -> str:
        return json.dumps(obj, separators=(",", ":"))

    invalid = [
        {"name": "not json", "reason": "malformed", "wire": "{\"type\": "},
        {"name": "missing seq", "reason": "malformed",
         "wire": wire({k: v for k, v in first.items() if k != "seq"})},
        {"name": "extra envelope field", "reason": "malformed", "wire": wire({**first, "extra": 1})},
        {"name": "negative stamp", "reason": "malformed", "wire": wire({**first, "stamp_ns": -5})},
        {"name": "wrong version", "reason": "wrong_version", "wire": wire({**first, "version": PROTOCOL_VERSION + 1})},
        {"name": "unknown type", "reason": "unknown_type", "wire": wire({**first, "type": "teleport"})},
        {"name": "payload missing field", "reason": "invalid_payload",
         "wire": wire({**first, "type": "cmo_pose", "payload": {"frame_id": "world"}})},
        {"name": "tlx rating off the 5-step grid", "reason": "invalid_payload",
         "wire": wire({**first, "type": "tlx_answer", "payload": {
             "prompt_id": "tlx-0", "set_index": 0, "pairwise_choices": [],
             "ratings": {"mental": 33, "physical": 60, "temporal": 40, "performance": 25, "effort": 55, "frustration": 20}}})},
        {"name": "NaN is not JSON", "reason": "malformed",
         "wire": wire(first).replace('"ack_seq":17', '"ack_seq":NaN')},
        {"name": "Infinity is not JSON", "reason": "malformed",
         "wire": wire(first).replace('"ack_seq":17', '"ack_seq":Infinity')},
        {"name": "-Infinity is not JSON", "reason": "malformed",
         "wire": wire(first).replace('"ack_seq":17', '"ack_seq":-Infinity')},
        # Valid JSON whose numbers no double or int64 holds: refused by range, not as malformed.
        {"name": "1e400 overflows a double", "reason": "non_finite",
         "wire": wire(first).replace('"ack_seq":17', '"ack_seq":1e400')},
        {"name": "-1e400 overflows a double", "reason": "non_finite",
         "wire": wire(first).replace('"stamp_ns":1000000000', '"stamp_ns":-1e400')},
        {"name": "a 401-digit decimal overflows a double", "reason": "non_finite",
         "wire": wire(first).replace('"ack_seq":17', '"ack_seq":1' + "0" * 400 + ".5")},
        {"name": "integer one above int64", "reason": "integer_out_of_range",
         "wire": wire(first).replace('"seq":0', '"seq":%d' % (INT64_MAX + 1))},
        {"name": "integer one below int64", "reason": "integer_out_of_range",
         "wire": wire(first).replace('"ack_seq":17', '"ack_seq":%d' % (INT64_MIN - 1))},
        {"name": "integer of 1000 digits", "reason": "integer_out_of_range",
         "wire": wire(first).replace('"ack_seq":17', '"ack_seq":' + "9" * 1000)},
        {"name": "oversized", "reason": "oversized",
         "wire": wire({**first, "payload": {"pad": "x" * MAX_MESSAGE_BYTES}})},
    ]
    return {"protocol_version": PROTOCOL_VERSION, "max_message_bytes": MAX_MESSAGE_BYTES,
            "valid": valid, "invalid": invalid}


def frame_vectors() -> dict:
    cases = []
    for (x, y, z, yaw_deg) in [(1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (1.0, -1.0, 0.9, 90),
                               (0.25, 0.5, 0.75, -30), (-1, 1, 0.5, 180)]:
        half = math.radians(yaw_deg) / 2
        q = (0.0, 0.0, round(math.sin(half), 9), round(math.cos(half), 9))
        cases.append({"protocol": {"position": [x, y, z], "quaternion": list(q)},
                      "unity": {"position": list(position_to_unity(x, y, z)),
                                "quaternion": list(quaternion_to_unity(*q))}})
    # A rotation about a tilted axis, to pin down the sign of every component.
    q = (0.1825742, 0.3651484, 0.5477226, 0.7302967)
    cases.append({"protocol": {"position": [0.3, -0.2, 1.1], "quaternion": list(q)},
                  "unity": {"position": list(position_to_unity(0.3, -0.2, 1.1)),
                            "quaternion": list(quaternion_to_unity(*q))}})
    return {"description": "protocol (right-handed, z up, x forward, y left) -> Unity (left-handed, y up, z forward)",
            "cases": cases}


def clock_vectors() -> dict:
    samples = [(1_000, 5_000_600, 5_000_700, 1_400), (2_000, 5_001_500, 5_001_600, 2_300),
               (3_000, 5_003_000, 5_003_050, 4_000)]
    rows = []
    for t in samples:
        s = clock_sample(*t)
        rows.append({"t1_ns": t[0], "t2_ns": t[1], "t3_ns": t[2], "t4_ns": t[3],
                     "offset_ns": s.offset_ns, "delay_ns": s.delay_ns})
    best = best_estimate([clock_sample(*t) for t in samples])
    return {"samples": rows, "burst_best": {"offset_ns": best.offset_ns, "delay_ns": best.delay_ns,
                                            "samples": best.samples}}


def render_all() -> dict[str, str]:
    return {"messages.json": _dump(message_vectors()), "frames.json": _dump(frame_vectors()),
            "clock.json": _dump(clock_vectors())}


def main() -> int:
    VECTOR_DIR.mkdir(exist_ok=True)
    for name, text in render_all().items():
        (VECTOR_DIR / name).write_text(text, encoding="utf-8")
        print(f"wrote {VECTOR_DIR / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
