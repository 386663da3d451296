"""``python -m mindvla.sims.experts``: the expert table."""

from mindvla.sims.experts.table import main

raise SystemExit(main())
