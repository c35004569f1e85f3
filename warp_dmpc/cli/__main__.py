from warp_dmpc.cli import main

main()
