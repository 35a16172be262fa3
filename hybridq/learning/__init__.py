"""Learning: the state encoding, the Q-table, rewards, the agents, the training tick and loop,
and the plain-Python reference of the tick. Imports maps, planning and world."""
