"""The paper's experiments: taxi (Figure 4) and continuous navigation (Figures 5 and 6)."""
