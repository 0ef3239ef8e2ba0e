from geo_reproduce.cli import main

main()
