"""Analysis room: the paper's embedding figure (Fig. 3) and the policy's motion accuracy on held-out data."""
