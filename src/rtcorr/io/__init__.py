"""The edges of rtcorr: frame sources and recorders. May import the core, never the app."""
