import asyncio, sys, subprocess, time, tempfile
from pathlib import Path
sys.path.insert(0, "benchmarks")
import bench_server as b
from rtcorr.app.monitor.server.admin import add_station, put_site
from rtcorr.app.monitor.server.context import ServerContext
from rtcorr.app.monitor.server.sites import parse_site_config
import numpy as np
tmp = tempfile.mkdtemp(); data = Path(tmp)/"data"
ctx = ServerContext.open(data); put_site(ctx, "s", parse_site_config(b.SITE)); tok = add_station(ctx, "st", "s"); ctx.db.close()
scene = b.SiteScene(); base = scene.image(1).pixels
bodies = []
for k in range(300):
    p = base.copy(); p[0,:4] = np.frombuffer(k.to_bytes(4,"little"), dtype=np.uint8); bodies.append(b.png(p))
port = b.free_port()
srv = subprocess.Popen([b.RTCORR, "server", "serve", "--data", str(data), "--port", str(port)], stdout=subprocess.DEVNULL)
time.sleep(3)
spy = None
if len(sys.argv) > 1:
    spy = subprocess.Popen([".venv/bin/py-spy", "record", "-p", str(srv.pid), "-d", "15", "-f", "raw", "-o", "/tmp/prof.txt", "-r", "200"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1)
import httpx
async def run():
    async with httpx.AsyncClient(timeout=60) as c:
        t=time.perf_counter()
        for k, body in enumerate(bodies):
            await b.upload(c, f"http://127.0.0.1:{port}", tok, body, k)
        return time.perf_counter()-t
cpu0 = b.cpu_s(srv.pid)
el = asyncio.run(run())
time.sleep(2)
print("sequential", len(bodies)/el, "uploads/s; server cpu ms/img", 1e3*(b.cpu_s(srv.pid)-cpu0)/len(bodies))
if spy: spy.wait()
srv.terminate(); srv.wait()
