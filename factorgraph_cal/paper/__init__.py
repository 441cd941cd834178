"""The paper's Tables 1 and 2 and Figures 4 and 5 reproduced, and the designed-experiment study."""
