from harvest.cli import main
import sys
sys.exit(main())
