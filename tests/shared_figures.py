"""Figures measured on ../shared (its README and the paper's Table 2), shared by the tests."""

# split: samples, scenes, mean / max subjects per scene of the ETH/UCY test sets
ETH_UCY_TEST = {
    "eth": (181, 70, 2.59, 5),
    "hotel": (1053, 301, 3.50, 8),
    "univ": (24334, 947, 25.70, 57),
    "zara1": (2253, 602, 3.74, 14),
    "zara2": (5833, 921, 6.33, 14),
}
# Constant velocity ADE / FDE on the same windows, to 4 decimals.
CV_TEST = {
    "eth": (0.9954, 2.2344),
    "hotel": (0.3227, 0.6169),
    "univ": (0.5242, 1.1651),
    "zara1": (0.4313, 0.9604),
    "zara2": (0.3257, 0.7285),
}
# The authors' weights through their own code: the paper's Table 2 Pishgu row, ADE / FDE in metres.
PAPER_ROW = {
    "eth": (1.100, 2.242),
    "hotel": (1.175, 2.175),
    "univ": (0.674, 1.370),
    "zara1": (0.453, 0.917),
    "zara2": (0.369, 0.733),
}
