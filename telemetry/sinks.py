"""Where a Rerun recording goes: ``--spawn``, ``--web``, ``--save FILE.rrd``, ``--connect-viewer``.

Several may be given at once: the recording is teed to each (``RecordingStream.set_sinks``).
"""

from __future__ import annotations

import argparse
import time

import rerun as rr

APPLICATION_ID = "autoil"
DEFAULT_VIEWER_PORT = 9876


def recording_id(fleet: str, run_id: str | None = None) -> str:
    """The recording id of one fleet run: every process that knows (fleet, run) writes into the
    same recording. Without a run id, one is made from the current time."""
    return f"{fleet}-{run_id or time.strftime('%Y%m%dT%H%M%S')}"


def add_sink_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("Rerun output (any combination)")
    g.add_argument("--spawn", action="store_true", help="start a Rerun viewer and stream to it")
    g.add_argument("--web", action="store_true", help="serve the web viewer (prints its URL)")
    g.add_argument("--web-port", type=int, default=9090, help="web viewer port (--web)")
    g.add_argument(
        "--grpc-port",
        type=int,
        default=DEFAULT_VIEWER_PORT,
        help="gRPC port of --web's data server and of --spawn's viewer",
    )
    g.add_argument("--save", metavar="FILE.rrd", help="write the recording to a file")
    g.add_argument(
        "--connect-viewer",
        metavar="URL",
        help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )


def open_recording(args: argparse.Namespace, rec_id: str) -> rr.RecordingStream:
    """A recording teed to every sink the flags ask for; ValueError when they ask for none."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=rec_id)
    sinks: list = []
    if args.save:
        sinks.append(rr.FileSink(args.save))
    if args.connect_viewer:
        sinks.append(rr.GrpcSink(args.connect_viewer))
    if args.spawn:
        rr.spawn(port=args.grpc_port, connect=False, recording=rec)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{args.grpc_port}/proxy"))
    server = None
    if args.web:
        server = rr.GrpcServerSink(port=args.grpc_port)
        sinks.append(server)
    if not sinks:
        raise ValueError(
            "say where the recording goes: --spawn, --web, --save FILE.rrd or --connect-viewer URL"
        )
    rec.set_sinks(*sinks)
    if server is not None:
        rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=server.uri)
        print(f"web viewer: http://127.0.0.1:{args.web_port}/?url={server.uri}", flush=True)
    return rec


def close_recording(rec: rr.RecordingStream, timeout_s: float = 10.0) -> None:
    """Flush everything to the sinks (files get their footer), then disconnect."""
    rec.flush(timeout_sec=timeout_s)
    rec.disconnect()
