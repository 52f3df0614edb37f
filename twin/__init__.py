"""The MuJoCo twin of the rig: franka-sim's FCI server on a MuJoCo world of the lab (arm,
Robotiq 2F-140, bench, objects), a Robotiq Modbus responder, HTTP cameras and a judge.
Run it with ``python -m twin`` (see ``twin/__main__.py``); set it up with
``scripts/twin-setup.sh``."""
