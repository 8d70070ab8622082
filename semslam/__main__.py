import sys

try:
    from semslam.cli.main import main
except KeyboardInterrupt:  # interrupted while starting up: nothing was written yet
    sys.stderr.write("semslam: interrupted\n")
    raise SystemExit(130) from None

raise SystemExit(main())
