"""``cell demo``: plan a grasp on a built-in object from a built-in demonstration."""


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="plan a grasp on a built-in object and write a PNG")
    p.add_argument("--png", default="out/demo.png", help="where to write the picture")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from cell.demo import run_demo

    return run_demo(args.png)
