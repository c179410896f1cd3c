"""The pure core of rtcorr: functions and small classes over NumPy arrays, no I/O."""
