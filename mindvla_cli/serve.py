"""``mindvla serve``: a run's policy behind openpi's websocket protocol, batching concurrent requests.

    mindvla serve --run runs/a6 --host 127.0.0.1 --port 8000
    mindvla eval --policy ws://127.0.0.1:8000 --suite libero_goal --workers 4   # any client, our protocols
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run directory whose last checkpoint is served")
    p.add_argument("--checkpoint", help="checkpoint of --run instead of 'last' (name or path)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default: loopback only)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--device", default="cpu", help="torch device of the policy")
    p.add_argument("--images", choices=["libero", "upright"], default="libero",
                   help="orientation of the images clients send: 'libero' (openpi's LIBERO client: robosuite's "
                        "raw frame rotated 180 degrees) or 'upright' (mindvla's); announced in the metadata")
    p.add_argument("--row-invariant", action="store_true",
                   help="run the network one request at a time inside each batch: bit-identical to in-process "
                        "evaluation on CPU, slower")


def run(args: argparse.Namespace) -> int:
    from mindvla.policies.remote import serve

    try:
        serve(args.run, host=args.host, port=args.port, device=args.device, images=args.images,
              row_invariant=args.row_invariant, checkpoint=args.checkpoint)
    except OSError as e:
        from mindvla.errors import UsageError

        raise UsageError(f"cannot listen on {args.host}:{args.port} ({e.strerror or e})") from None
    return 0
