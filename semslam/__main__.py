from semslam.cli.main import main

raise SystemExit(main())
