# Task 1 of the paper (§6): grasp the box from the top and drop it into the open bin b2.
name: task1
description: a_1 = grasp_top · drop; a'_1 = grasp_top · translate · grasp_top · drop
sequence: [grasp_top, drop]
alternatives:
  - [grasp_top, translate, grasp_top, drop]
transitions:                 # the insertion search tries each macro at every position
  - [grasp_top, translate]
decision: {c_min: -10.0, alpha: 10.0}
