import sys

from sb3_hjsafe.cli import main

sys.exit(main())
