"""`clidd-bag info`: topics, types, counts, duration, and image sizes / encodings."""
from __future__ import annotations

from pathlib import Path

from msg_adapters import AdapterError, decode_compressed

from ..bagio import COMPRESSED_IMAGE, IMAGE, BagReader


def _image_format(reader: BagReader, conn, raw: bytes) -> dict:
    msg = reader.deserialize(raw, conn.msgtype)
    if conn.msgtype == IMAGE:
        return {"width": int(msg.width), "height": int(msg.height), "encoding": msg.encoding}
    try:
        pixels, encoding = decode_compressed(msg)
    except AdapterError as exc:
        return {"format": msg.format, "error": str(exc)}
    return {"width": int(pixels.shape[1]), "height": int(pixels.shape[0]),
            "encoding": encoding, "format": msg.format}


def bag_info(path: str | Path) -> dict:
    """Everything ``info`` prints, as a JSON-ready dict. Image formats come from the first
    message of each image topic; counts from the bag's metadata."""
    with BagReader(path) as reader:
        topics = reader.topics()
        images = {}
        wanted = [c for c in reader.connections if c.msgtype in (IMAGE, COMPRESSED_IMAGE)]
        # no connections would mean every message to the reader
        for conn, _, raw in reader.messages(wanted) if wanted else ():
            if conn.topic not in images:
                images[conn.topic] = _image_format(reader, conn, raw)
            if len(images) == len({c.topic for c in wanted}):
                break
        duration_s = reader.duration_ns * 1e-9
        return {
            "path": str(path),
            "start_s": reader.start_ns * 1e-9,
            "duration_s": duration_s,
            "messages": reader.message_count,
            "topics": [
                {"name": t.name, "type": t.msgtype, "count": t.count,
                 "rate_hz": (t.count - 1) / duration_s if duration_s > 0 and t.count > 1
                 else None, **({"image": images[t.name]} if t.name in images else {})}
                for t in sorted(topics.values(), key=lambda t: t.name)],
        }


def format_info(info: dict) -> str:
    lines = [f"bag:       {info['path']}",
             f"start:     {info['start_s']:.6f} s",
             f"duration:  {info['duration_s']:.3f} s",
             f"messages:  {info['messages']}",
             "topics:"]
    width = max(len(t["name"]) for t in info["topics"])
    for t in info["topics"]:
        rate = f"{t['rate_hz']:.1f} Hz" if t["rate_hz"] else "-"
        line = f"  {t['name']:<{width}}  {t['type']:<34} {t['count']:>6} msgs  {rate:>8}"
        image = t.get("image")
        if image and "error" in image:
            line += f"  [{image['format']}: undecodable: {image['error']}]"
        elif image:
            line += f"  {image['width']}x{image['height']} {image['encoding']}"
            if "format" in image:
                line += f" ({image['format']})"
        lines.append(line)
    return "\n".join(lines)
