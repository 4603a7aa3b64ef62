"""``python -m cell.pendant``: the pendant on its own, as a Zenoh client of a running service."""

from __future__ import annotations

import argparse
import signal
import threading
from pathlib import Path
from cell.config import CELL_YAML
from cell.configs import load_all

from .config import load_pendant_config
from .runner import PendantServer


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cell.pendant", description=__doc__)
    p.add_argument("--config", default=str(CELL_YAML), help="cell config (cell id, endpoint, pendant.port, its files)")
    p.add_argument("--pendant-config", help="pendant settings (login, hosts, limits); default: files.pendant of --config")
    p.add_argument("--connect", help="Zenoh endpoint of the service or router (default bus.listen)")
    p.add_argument("--port", type=int, help="HTTP port (default pendant.port; 0 = a free one)")
    p.add_argument("--host", help="bind address (default pendant.yaml host, loopback)")
    p.add_argument("--user", help="Zenoh principal when auth is on (pendant)")
    p.add_argument("--password-file")
    p.add_argument("--insecure", action="store_true",
                   help="allow a non-loopback --host with the pendant's login turned off (logged as a warning)")
    a = p.parse_args(argv)
    configs = load_all(a.config)
    cfg = configs.cell
    pw = Path(a.password_file).read_text(encoding="utf-8").strip() if a.password_file else None
    srv = PendantServer(a.connect or cfg.bus.listen, cfg.cell_id, cfg.pendant.port if a.port is None else a.port,
                        a.host, a.user, pw, settings=load_pendant_config(a.pendant_config or cfg.files.pendant),
                        gripper=configs.gripper, insecure=a.insecure).start()
    print(f"pendant: {srv.url} (Zenoh client of {srv.connect})", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    srv.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
