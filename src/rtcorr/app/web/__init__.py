"""The live measurement app in the browser, ``rtcorr gui`` (thesis section 6.1, Fig. 6.1).

`controller` holds the state and the threads (acquisition, measurement) in plain Python;
`server` puts the REST and WebSocket API in front of it (FastAPI, uvicorn) and serves the
page in ``static/``. Only `controller` is imported here, so that the API can be used
without the web extra.
"""
