from fusionloc.cli import main

main()
