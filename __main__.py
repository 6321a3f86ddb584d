"""``python -m velheal``: the command line."""

from velheal.pipelines.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
