import sys

from sceneloc.cli.main import main

sys.exit(main())
