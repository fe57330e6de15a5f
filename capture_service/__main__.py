from capture_service.cli import main

raise SystemExit(main())
