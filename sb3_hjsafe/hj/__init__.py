"""The Hamilton-Jacobi core both algorithms share: the reach-avoid target and its discount schedule, margin sources,
the margin replay buffers, what HJDQN and HJDDPG add to their SB3 parents, and the registry of the two algorithms."""
