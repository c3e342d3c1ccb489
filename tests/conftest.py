import pathlib
import sys

# bench/ holds the evaluation harness and the peers' safe set-up (bench/peers.py), shared with the tests.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "bench"))
