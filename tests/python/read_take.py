"""Reads a take with the official MCAP Python reader and decodes every message with the
protobuf schemas embedded in the file (what Foxglove does), then prints a JSON summary.

Usage: python3 read_take.py TAKE.mcap
"""

import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(path: str) -> None:
    channels = {}
    sizes = {}
    calibration = {}
    transforms = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = [a.name for a in reader.iter_attachments()]
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            entry = channels.setdefault(channel.topic, {"schema": schema.name, "count": 0, "log_times": []})
            entry["count"] += 1
            entry["log_times"].append(message.log_time)
            if schema.name == "foxglove.RawImage":
                assert message.log_time == decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos
                assert len(decoded.data) == decoded.step * decoded.height, channel.topic
                sizes[channel.topic] = [decoded.width, decoded.height, decoded.encoding]
            elif schema.name == "foxglove.CameraCalibration":
                calibration[decoded.frame_id] = {"K": list(decoded.K), "D": list(decoded.D), "model": decoded.distortion_model}
            elif schema.name == "foxglove.FrameTransform":
                t = decoded.translation
                q = decoded.rotation
                transforms.append({
                    "parent": decoded.parent_frame_id,
                    "child": decoded.child_frame_id,
                    "translation": [t.x, t.y, t.z],
                    "rotation_xyzw": [q.x, q.y, q.z, q.w],
                })
    out = {
        "statistics": {
            "message_count": summary.statistics.message_count,
            "channel_message_counts": {str(k): v for k, v in summary.statistics.channel_message_counts.items()},
        },
        "channels": {k: {"schema": v["schema"], "count": v["count"], "sorted": v["log_times"] == sorted(v["log_times"])} for k, v in channels.items()},
        "image_sizes": sizes,
        "calibration": calibration,
        "transforms": transforms,
        "metadata": metadata,
        "attachments": attachments,
    }
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
