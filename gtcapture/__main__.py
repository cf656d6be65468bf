from gtcapture.cli import main

raise SystemExit(main())
