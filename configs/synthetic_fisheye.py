r"""The tiny synthetic recipe (`synthetic_tiny.py`) through a rig of four OpenCV fisheye cameras.

The same scenes rendered through `data.synthetic.rig = 'fisheye4'` (data/rig.py: bumper cameras front and back,
mirror cameras left and right, 170 deg across the 196 px width, Kannala-Brandt k1..k4), so images and labels
agree by construction; the batch carries each camera's model and distortion and PA-DA projects through them.

  python train.py --config configs/synthetic_fisheye.py
  python train.py --config configs/synthetic_fisheye.py --config.data.ignore_distortion=True \
      --config.workdir=runs/synthetic_fisheye_as_pinhole        # the control: the same images read as pinholes
"""

import ml_collections

from configs import synthetic_tiny


def get_config() -> ml_collections.ConfigDict:
  config = synthetic_tiny.get_config()
  config.workdir = 'runs/synthetic_fisheye'
  config.data.root = 'data/synthetic_fisheye'
  config.data.synthetic.rig = 'fisheye4'
  config.model.num_cameras = 4
  # 900 steps (the pinhole default's 600 plus what four cameras instead of six save): ~13.5 min on 2 quiet
  # cores, data generation and validation included (README).
  config.train.steps = 900
  config.train.eval_every = 900
  return config
