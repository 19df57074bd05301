from dkl2prism.cli import main

raise SystemExit(main())
