"""clutchd: sensorless adaptive slip-engagement control of a hybrid's wet engine clutch."""

__version__ = "0.1.0"
