from facecap.cli import main

main()
