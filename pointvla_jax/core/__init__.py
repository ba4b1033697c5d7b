"""The bottom layer: pure functions and errors that every other package may use, importing none of them.

  diffusion               noise schedules (diffusers' semantics), training targets, the DDIM loop
  losses                  loss terms as (sum, count), so any split of a batch divides once
  points                  point-cloud checks, depth → points, crop and sampling (+ farthest_point_kernel)
  staging                 directories written all or nothing (staged beside, swapped in)
  errors                  errors raised by more than one layer
  tensorflow_env          TensorFlow's environment, set before its import (quiet, oneDNN off)
"""
