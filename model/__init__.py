"""The math and the model, the bottom layer that every other package stands on: SO(3), the
airframe and its aerodynamics, the gains, the VNF and local control laws, the forefront law, the
operator command, the scenario and fault plans, and the per-tick model of the whole platoon
(model/tick.py) that both the in-process simulation and the roles step. It imports nothing of the
layers above (tests/test_layers.py). docs/SYMBOLS.md has the symbol table."""
