from jaxschur.cli import main

raise SystemExit(main())
