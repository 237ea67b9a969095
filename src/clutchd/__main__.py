import sys

from clutchd.cli import main

sys.exit(main())
