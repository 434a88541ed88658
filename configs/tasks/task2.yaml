# Task 2 of the paper (§6): grasp the box from the side and insert it into the tight slot b1.
name: task2
description: a_2 = grasp_side · insert; a'_2 = grasp_top · translate · grasp_side · insert
sequence: [grasp_side, insert]
alternatives:
  - [grasp_top, translate, grasp_side, insert]
transitions:
  - [grasp_top, translate]
decision: {c_min: -10.0, alpha: 10.0}
