from dvla_data.cli import main

main()
