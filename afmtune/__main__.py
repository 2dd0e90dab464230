from afmtune.cli import main

raise SystemExit(main())
