"""``deepipc export-foxglove IN.mcap [IN2.mcap...] OUT.mcap``: a recording as Foxglove shows it.

The recorder keeps samples bit-exact in the ``deepipc-msgpack`` encoding, which Foxglove cannot read. This export
writes a second MCAP through ``foxglove-sdk``'s MCAP writer with the topics and schemas of ``nodes.foxglove_map``
(the ones ``deepipc view`` serves live, so ``deploy/foxglove/deepipc.json`` opens both): Foxglove's well-known
schemas in their protobuf encoding (images as bytes, not base64 text), every key's fields as JSON for plots.
``deepipc/recorder/stats`` (the recorder's JSON counters) is copied, and so are the metadata records. Depth is
kept metric (RawImage 16UC1 millimetres) unless ``--depth colormap``. The output appears whole or not at all: it is
written beside its final name and renamed when complete.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from bus.codec import MessageError, decode
from bus.mcap_io import MESSAGE_ENCODING, ReadResult, iter_file
from nodes.foxglove_map import Channels, Images, Json, Mapper, bev_pixel, colorize  # noqa: F401 (re-exported)


def export(inputs: list[str | Path], output: str | Path, *, jpeg_quality: int = 90, image_scale: float = 1.0,
           level: int = 3, depth: str = "raw16") -> dict:
    """Writes the Foxglove view of the recording(s); returns counts per exported topic and what was skipped."""
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    output = Path(output)
    mapper = Mapper(Images(jpeg_quality, image_scale, depth))
    tmp = output.with_name(output.name + ".partial")
    ctx = foxglove.Context()  # its own: channels of an earlier export or a live view are not written here
    # Chunks of 8 MB compress better than the default 1 MB (images dominate); one thread: the export shares the
    # machine with a running pipeline, which must not lose its cores to compression.
    writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=ctx, writer_options=MCAPWriteOptions(
        compression=MCAPCompression.Zstd, compression_level=level, chunk_size=8 * 1024 * 1024,
        compression_threads=0))
    out = Channels(ctx)
    skipped: dict[str, str] = {}
    truncated = []
    try:
        for path in inputs:
            res = ReadResult()
            for rec in iter_file(path, res):
                ch = rec.channel
                if ch.message_encoding == "json":
                    s = json.loads(ch.schema_data) if ch.schema_encoding == "jsonschema" and ch.schema_data else {}
                    out.log(ch.topic, Json(ch.schema_name or ch.topic, s or {"type": "object"}, bytes(rec.data)),
                            rec.log_time)
                    continue
                if ch.message_encoding != MESSAGE_ENCODING:
                    skipped.setdefault(ch.topic, f"encoding {ch.message_encoding}")
                    continue
                try:
                    m = decode(*rec.sample())
                except (MessageError, ValueError) as e:
                    skipped.setdefault(ch.topic, str(e))
                    continue
                for topic, msg in mapper.convert(ch.topic, m):
                    out.log(topic, msg, rec.log_time)
            if res.truncated:
                truncated.append(str(path))
            for name, md in res.metadata:
                writer.write_metadata(name, {k: v if isinstance(v, str) else json.dumps(v) for k, v in md.items()})
        writer.write_metadata("deepipc.foxglove", {"inputs": json.dumps([str(p) for p in inputs]),
                                                   "topics": json.dumps(out.counts), "skipped": json.dumps(skipped)})
        out.close()
        writer.close()
        os.replace(tmp, output)
    except BaseException:
        writer.close()
        tmp.unlink(missing_ok=True)
        raise
    return {"topics": dict(sorted(out.counts.items())), "skipped": skipped, "truncated_inputs": truncated}


# -- the command -----------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("paths", nargs="+", metavar="PATH", help="input recording(s), then the output file (last)")
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality of camera colour (default 90)")
    p.add_argument("--image-scale", type=float, default=1.0, help="scale every image by this factor (default 1)")
    p.add_argument("--level", type=int, default=3, help="zstd level of the output chunks (default 3)")
    p.add_argument("--depth", choices=("raw16", "colormap"), default="raw16",
                   help="depth as 16-bit millimetres (default: metric, Foxglove colours it) or a colour-mapped JPEG")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    if len(args.paths) < 2:
        print("error: give the input recording(s) and the output file", file=sys.stderr)
        return 2
    inputs, output = [Path(p) for p in args.paths[:-1]], Path(args.paths[-1])
    from bus.recording_check import mcap_problem

    for p in inputs:
        problem = mcap_problem(p)
        if problem:
            print(f"error: {p}: {problem}", file=sys.stderr)
            return 2
    if output.resolve() in {p.resolve() for p in inputs}:
        print("error: the output would overwrite an input", file=sys.stderr)
        return 2
    if not 0 < args.image_scale <= 4:
        print("error: --image-scale must be in (0, 4]", file=sys.stderr)
        return 2
    if not 1 <= args.jpeg_quality <= 100:
        print("error: --jpeg-quality must be in [1, 100]", file=sys.stderr)
        return 2
    if not 1 <= args.level <= 19:
        print("error: --level must be in [1, 19] (zstd)", file=sys.stderr)
        return 2
    summary = export(inputs, output, jpeg_quality=args.jpeg_quality, image_scale=args.image_scale,
                     level=args.level, depth=args.depth)
    if args.json:
        print(json.dumps(summary))
    else:
        for t, n in summary["topics"].items():
            print(f"{t}: {n}")
        for t, why in summary["skipped"].items():
            print(f"skipped {t}: {why}")
        for p in summary["truncated_inputs"]:
            print(f"note: {p} ends early (read up to its last complete chunk)")
        print(f"wrote {output}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="deepipc export-foxglove", description=__doc__.split("\n\n")[0], allow_abbrev=False)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
