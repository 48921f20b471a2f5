"""``raxel show``: the pattern player's command (the capture commands are in ``capture_commands.py``).

``add_show_command(cli)`` adds it to the command line (see ``cli.CommandLine``).
"""

from __future__ import annotations

__all__ = ["add_show_command"]


def add_show_command(cli) -> None:
    """Add ``raxel show FRAMES_DIR`` to ``cli.commands``."""
    s = cli.commands.add_parser(
        "show", help="the pattern player: serve a frame sequence to a browser shown full screen on the monitor")
    s.add_argument("frames", metavar="FRAMES_DIR",
                   help="folder written by raxel patterns generate (sequence.json + NNNN.png), at the monitor's "
                        "native resolution")
    s.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (0.0.0.0: every interface, for a driver or browser on another machine)")
    s.add_argument("--port", type=int, default=8765, help="TCP port (0: any free one)")
    s.add_argument("--headless", action="store_true",
                   help="no browser: run the page's logic in this process (tests, demo; nothing is displayed)")
    s.add_argument("--present-delay-s", type=float, default=0.0,
                   help="--headless: seconds the page takes to present a frame (a simulated display latency)")
    s.set_defaults(func=_cmd_show)


def _cmd_show(args, cli) -> int:
    import math
    import sys
    import time

    from .player_server import serve

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: expected 0..65535, got {args.port}")
    if not (math.isfinite(args.present_delay_s) and 0 <= args.present_delay_s <= 60):
        raise ValueError(f"--present-delay-s: expected seconds in [0, 60], got {args.present_delay_s}")
    if args.present_delay_s and not args.headless:
        raise ValueError("--present-delay-s: only with --headless (a browser has its own latency)")
    handle = serve(args.frames, args.host, args.port)
    page = None
    try:
        w, h = handle.player.frames.screen_size
        print(f"raxel show: {len(handle.player.frames.paths)} frames {w}x{h} from {args.frames} at {handle.url}\n"
              f"  open it in a browser on the monitor's computer and click it (or press a key) for full screen;"
              f" drivers: raxel capture ... --player {handle.url}; Ctrl-C stops", flush=True)
        if handle.player.frames.sequence.bit_depth != 8:
            print(f"raxel show: warning: the frames are {handle.player.frames.sequence.bit_depth}-bit; a browser's canvas "
                  f"shows 8 bits (chromium: the high byte), so generate the monitor's frames with --bit-depth 8",
                  file=sys.stderr)
        if args.headless:
            from .headless_page import HeadlessPage

            page = HeadlessPage(handle.url, present_delay_s=args.present_delay_s).start()
        while True:     # until Ctrl-C / SIGTERM: a signal may land in a server thread, so the main thread
            time.sleep(0.2)     # wakes up regularly to run its Python handler
    finally:
        if page is not None:
            page.close()
        handle.close()
    return 0
