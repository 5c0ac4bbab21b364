"""``python -m factored_reco`` runs the CLI."""

from factored_reco.cli import main

raise SystemExit(main())
