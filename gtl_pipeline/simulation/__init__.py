"""Closed-loop simulation of planned walking steps in MuJoCo (issue 17, items 3-4).

model.py      the MuJoCo model of one morphology, built from the Pinocchio model the NLP uses
controller.py joint PD + planned torques as feed-forward, within the torque limits
balance.py    balance feedback on the joint targets (ankle strategy on the capture point, pelvis attitude)
walk.py       chaining steps (mirrored on odd steps), the simulation loop and its log
tasks.py      task sequences that change from step to step
metrics.py    falls, CoP excursions, tracking error, achieved vs desired speed
render.py     a strip of frames of one walk (MuJoCo's offscreen renderer, or a stick figure)
command.py    `gtl simulate`
"""
import os

# headless offscreen rendering (render.py): MuJoCo reads this when it is first imported
os.environ.setdefault("MUJOCO_GL", "egl")
