from agents.coach.bc.cli import main

main()
