"""``afmtune bridge --port P [--device sim|nidaqmx]``: the hardware bridge daemon."""

from __future__ import annotations

import logging


def add_arguments(p) -> None:
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=7700, help="TCP port (default 7700)")
    p.add_argument(
        "--device",
        default="sim",
        choices=["sim", "nidaqmx"],
        help="DAQ driver: sim (digital twin) or nidaqmx (untested without hardware)",
    )
    p.add_argument(
        "--heartbeat-timeout",
        type=float,
        default=0.5,
        metavar="S",
        help="fail safe after this many seconds without a message (default 0.5)",
    )
    p.add_argument(
        "--ramp",
        type=float,
        default=0.05,
        metavar="S",
        help="ramp outputs to 0 V over this many seconds on fail-safe (default 0.05)",
    )
    p.add_argument("--seed", type=int, default=0, help="(sim) random seed of the twin")
    p.add_argument(
        "--record",
        metavar="FILE",
        help="(sim) append every output sample written to FILE (.npy chunks)",
    )


def make_driver(args):
    if args.device == "sim":
        from bridge.drivers.sim import SimTwinDriver

        return SimTwinDriver(seed=args.seed, record_path=args.record)
    from bridge.drivers.nidaqmx_driver import NidaqmxDriver

    return NidaqmxDriver()


def run(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not (1 <= args.port <= 65535) and args.port != 0:
        print("afmtune bridge: --port must be in 1..65535")
        return 2
    from bridge.daemon import run_daemon

    run_daemon(make_driver(args), args.host, args.port, args.heartbeat_timeout, args.ramp)
    return 0
