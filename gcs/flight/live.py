"""``gcs fly --live [PORT]``: a read-only page on 127.0.0.1 showing the flight as it happens.

The control loop only appends one tuple per tick to a bounded buffer (:meth:`LiveFeed.append`, a
``collections.deque`` with ``maxlen``: O(1), no lock, nothing waited for); a daemon thread serves the
page and its data (``http.server`` of the standard library) and copies the buffer when asked
(``deque.copy`` runs in C under the GIL, so it never sees a half-appended buffer).  The page (inline
JavaScript and canvas, nothing fetched from the network) asks for the new samples every 50 ms on a fixed
schedule and draws the path from above and the altitude against time (desired, measured, predicted), the
error norm, the RMS error over the metrics window (the summary's ``rms_position_error_m``, computed by the
page from every sample it received), the tilt, mode and arming, the round trip and the telemetry age of
every vehicle.  ``window.gcsLive`` holds the page's own counters (polls, failed polls, one log entry per
update that received and drew new samples: its ``performance.now()`` [ms], samples, points drawn).

Routes: ``/`` the page; ``/data?since=SEQ`` JSON ``{"seq", "columns", "vehicles": {label: {"status",
"samples", "total", "window_s"}}}`` with the samples numbered after SEQ, how many the vehicle has appended
in all and its metrics window [s]; ``/health`` ``ok``.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
import threading
from collections import deque
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlparse

from gcs.flight.attach import metrics_window

#: One sample per tick: its number, mission time [s], measured, desired and predicted position (NED [m]),
#: the error norm [m], the tilt [deg].
SAMPLE_COLUMNS = ("seq", "t", "x", "y", "z", "x_d", "y_d", "z_d", "x_p", "y_p", "z_p", "error_m", "tilt_deg")
#: Samples kept per vehicle (a minute at 100 Hz).
BUFFER = 6000
DEFAULT_PORT = 8765


class LiveFeed:
    """The bounded buffers the control loop appends to, one per vehicle, and each vehicle's status.

    Parameters
    ----------
    maxlen : int
        Samples kept per vehicle.
    """

    def __init__(self, maxlen: int = BUFFER) -> None:
        self.maxlen = maxlen
        self.samples: dict[str, deque] = {}
        self.status: dict[str, dict] = {}
        self.totals: dict[str, int] = {}
        self.windows: dict[str, Callable[[], tuple[float, float]] | None] = {}
        self._seq = itertools.count(1)

    def add_vehicle(self, label: str, window: Callable[[], tuple[float, float]] | None = None) -> None:
        """Make the vehicle's buffer (before the loop starts: the loop never creates one).

        ``window`` gives, when the page asks, the mission-time span [s] its summary scores (the page
        computes the same RMS error over it); None: the page shows no RMS.
        """
        self.samples.setdefault(label, deque(maxlen=self.maxlen))
        self.status.setdefault(label, {})
        self.totals.setdefault(label, 0)
        self.windows[label] = window

    def append(self, label: str, sample: tuple) -> None:
        """One tick's sample (SAMPLE_COLUMNS without ``seq``); O(1), never waits."""
        self.samples[label].append((next(self._seq), *sample))
        self.totals[label] += 1

    def set_status(self, label: str, status: dict) -> None:
        """Replace the vehicle's status (mode, armed, round trip ...): one reference assignment."""
        self.status[label] = status

    def snapshot(self, since: int = 0) -> dict:
        """The samples numbered after ``since`` of every vehicle, their status, how many were appended in
        all (``total``: the page knows when it missed some) and the metrics window (called by the server)."""
        vehicles = {}
        top = since
        for label, buf in list(self.samples.items()):
            total = self.totals.get(label, 0)  # (read before the copy: never more than the page can get)
            held = buf.copy()
            first = len(held)
            while first and held[first - 1][0] > since:  # the new ones are at the end
                first -= 1
            rows = [[v if not isinstance(v, float) or math.isfinite(v) else None for v in row]
                    for row in itertools.islice(held, first, None)]
            if rows:
                top = max(top, rows[-1][0])
            window = self.windows.get(label)
            vehicles[label] = {"status": self.status.get(label, {}), "samples": rows, "total": total,
                               "window_s": list(window()) if window is not None else None}
        return {"seq": top, "columns": list(SAMPLE_COLUMNS), "vehicles": vehicles}


class LiveServer:
    """The page's HTTP server on 127.0.0.1:``port`` in a daemon thread (``port`` 0: any free one).

    Parameters
    ----------
    feed : LiveFeed
    port : int
    """

    def __init__(self, feed: LiveFeed, port: int = DEFAULT_PORT) -> None:
        self.feed = feed
        handler = type("LiveHandler", (_Handler,), {"feed": feed})
        try:
            self.httpd = ThreadingHTTPServer(("127.0.0.1", port), handler)
        except OSError as exc:
            raise ValueError(f"--live: cannot listen on 127.0.0.1:{port}: {exc.strerror or exc}") from None
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                       name="gcs-live", daemon=True)

    @property
    def url(self) -> str:
        """Where the page is."""
        return f"http://127.0.0.1:{self.port}/"

    def start(self) -> LiveServer:
        """Serve from now on."""
        self.thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and close the socket."""
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(2.0)


class _Handler(BaseHTTPRequestHandler):
    feed: LiveFeed

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        url = urlparse(self.path)
        if url.path == "/":
            self._send(200, "text/html; charset=utf-8", PAGE.encode())
        elif url.path == "/data":
            try:
                since = int(parse_qs(url.query).get("since", ["0"])[0])
            except ValueError:
                since = 0
            body = json.dumps(self.feed.snapshot(since), separators=(",", ":"), allow_nan=False,
                              default=float).encode()
            self._send(200, "application/json", body)
        elif url.path == "/health":
            self._send(200, "text/plain", b"ok")
        else:
            self._send(404, "text/plain", b"not found")

    def _send(self, code: int, kind: str, body: bytes) -> None:
        self.send_response(code)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - http.server's signature
        return  # (the flight's stderr is for the flight)


PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>gcs live</title><link rel="icon" href="data:,">
<style>
body{font:13px sans-serif;margin:8px;background:#fafafa}
canvas{background:#fff;border:1px solid #ccc;margin:4px}
table{border-collapse:collapse}td,th{padding:2px 8px;border-bottom:1px solid #ddd;text-align:right}
.k span{display:inline-block;width:18px;height:3px;margin:0 4px 3px 10px}
#feed{margin-left:16px;color:#555}
</style></head><body>
<div class="k">gcs live (read-only)
<span style="background:#aaa"></span>desired<span style="background:#1f77b4"></span>measured
<span style="background:#ff7f0e"></span>predicted<b id="feed">connecting</b></div>
<canvas id="top" width="420" height="420"></canvas><canvas id="alt" width="620" height="420"></canvas>
<table id="tab"><tr><th>vehicle</th><th>t [s]</th><th>error [mm]</th><th>RMS error [mm]</th><th>tilt [deg]</th>
<th>mode</th><th>armed</th><th>round trip [ms]</th><th>telemetry age [ms]</th><th>late ticks</th></tr></table>
<script>
"use strict";
// Poll every PERIOD_MS on a fixed schedule (a slow answer does not push the next poll back).
const PERIOD_MS=50, KEEP=6000, LOG=20000;
let seq=0, due=0; const V={};
// The page's own counters: one log entry per update that received new samples and drew them.
const live=globalThis.gcsLive={updates:0,polls:0,failed:0,log:[]};
function col(c){return {t:1,x:2,y:3,z:4,xd:5,yd:6,zd:7,xp:8,yp:9,zp:10,e:11,tilt:12}[c];}
function score(s,r){
  // RMS of the error norm over the metrics window, as the summary scores it (every sample in [w0, w1])
  const w=s.window, t=r[1], e=r[11];
  if(!w||!(t>=w[0]&&t<=w[1]))return;
  if(Number.isFinite(e)){s.sum2+=e*e;s.n++;}else s.bad=true;
}
async function poll(){
  live.polls++;
  try{
    const r=await fetch("/data?since="+seq,{cache:"no-store"}); if(!r.ok)throw new Error("HTTP "+r.status);
    const d=await r.json(); let fresh=0;
    for(const [k,v] of Object.entries(d.vehicles)){
      const s=V[k]||(V[k]={rows:[],status:{},window:null,sum2:0,n:0,bad:false,received:0,total:0});
      s.status=v.status; s.window=v.window_s||s.window; s.total=v.total;
      for(const row of v.samples)score(s,row);
      s.received+=v.samples.length; fresh+=v.samples.length;
      s.rows.push(...v.samples); if(s.rows.length>KEEP)s.rows.splice(0,s.rows.length-KEEP);
    }
    seq=d.seq;
    const points=draw();
    if(fresh){live.updates++;live.log.push({ms:performance.now(),samples:fresh,points});
      if(live.log.length>LOG)live.log.splice(0,live.log.length-LOG);}
    const now=performance.now(), recent=live.log.filter(u=>u.ms>now-2000).length/2;
    document.getElementById("feed").textContent="receiving: "+recent.toFixed(1)+" updates/s";
  }catch(e){
    live.failed++;
    document.getElementById("feed").textContent=
      "no data ("+e.message+"): the flight is over or the ground station stopped";
  }
  const now=performance.now(); due=Math.max(due+PERIOD_MS,now); setTimeout(poll,due-now);
}
function bounds(get){let lo=Infinity,hi=-Infinity;for(const k in V)for(const r of V[k].rows)for(const g of get){
  const v=r[g];if(Number.isFinite(v)){lo=Math.min(lo,v);hi=Math.max(hi,v);}}
  if(!(hi>lo)){lo-=1;hi+=1;} const m=0.05*(hi-lo); return [lo-m,hi+m];}
function line(ctx,rows,fx,fy,color,w){ctx.strokeStyle=color;ctx.lineWidth=w;ctx.beginPath();let on=false,n=0;
  for(const r of rows){const X=fx(r),Y=fy(r);if(!Number.isFinite(X)||!Number.isFinite(Y)){on=false;continue;}
  if(on)ctx.lineTo(X,Y);else{ctx.moveTo(X,Y);on=true;}n++;}ctx.stroke();return n;}
function draw(){
  const top=document.getElementById("top").getContext("2d"), alt=document.getElementById("alt").getContext("2d");
  top.clearRect(0,0,420,420); alt.clearRect(0,0,620,420);
  const [e0,e1]=bounds([col("y"),col("yd"),col("yp")]), [n0,n1]=bounds([col("x"),col("xd"),col("xp")]);
  const s=Math.min(400/(e1-e0),400/(n1-n0));
  const ex=r=>10+(r-e0)*s, ny=r=>410-(r-n0)*s;
  let t0=Infinity,t1=-Infinity,points=0;
  for(const k in V){const R=V[k].rows;
    if(R.length){t0=Math.min(t0,R[0][1]);t1=Math.max(t1,R[R.length-1][1]);}}
  if(!(t1>t0)){t1=t0+1;}
  const [u0,u1]=bounds([col("z"),col("zd"),col("zp")]);
  const tx=t=>40+(t-t0)/(t1-t0)*570, uy=z=>10+(z-u0)/(u1-u0)*400;
  for(const k in V){const R=V[k].rows;
    points+=line(top,R,r=>ex(r[3+3]),r=>ny(r[2+3]),"#aaa",4);
    points+=line(top,R,r=>ex(r[9]),r=>ny(r[8]),"#ff7f0e",1.5);
    points+=line(top,R,r=>ex(r[3]),r=>ny(r[2]),"#1f77b4",1);
    points+=line(alt,R,r=>tx(r[1]),r=>uy(r[7]),"#aaa",4);
    points+=line(alt,R,r=>tx(r[1]),r=>uy(r[10]),"#ff7f0e",1.5);
    points+=line(alt,R,r=>tx(r[1]),r=>uy(r[4]),"#1f77b4",1);}
  top.fillStyle="#333";top.fillText("from above: North up, East right",12,14);
  alt.fillStyle="#333";alt.fillText("altitude (z down, up drawn up) against mission time",44,14);
  alt.fillText(t0.toFixed(1)+" s",40,415);alt.fillText(t1.toFixed(1)+" s",580,415);
  const tab=document.getElementById("tab"); while(tab.rows.length>1)tab.deleteRow(1);
  for(const k of Object.keys(V).sort()){const v=V[k], R=v.rows, r=R[R.length-1]||[], st=v.status, row=tab.insertRow();
    const f=(x,d)=>Number.isFinite(x)?x.toFixed(d):"-";
    const armed=st.armed===undefined?"-":(st.armed?"armed":"disarmed");
    const rms=v.bad?NaN:(v.n?Math.sqrt(v.sum2/v.n):NaN);
    const partial=v.received<v.total?" (partial: "+(v.total-v.received)+" samples missed)":"";
    const cells=[k,f(r[1],1),f(1000*r[11],1),Number.isFinite(rms)?(1000*rms).toPrecision(4)+partial:"-",f(r[12],1),
      st.mode??"-",armed,f(st.rtt_ms,1),f(st.telemetry_age_ms,1),st.late_ticks??"-"];
    for(const c of cells)row.insertCell().textContent=c;
    const cell=row.cells[3];  // the full value and what it covers, for whoever reads the page
    cell.dataset.rmsM=String(rms); cell.dataset.samples=String(v.n);
    cell.title=v.window?"over mission time "+v.window[0]+" to "+v.window[1]+" s, "+v.n+" samples":"no metrics window";}
  return points;
}
poll();
</script></body></html>
"""


def start_live(flights: list, port: int | None) -> LiveServer | None:
    """Serve the page for these flights (``MissionFlight``s, their ``live`` set) if ``port`` is not None;
    its address goes to stderr even with ``--quiet``.

    Returns
    -------
    LiveServer or None
        The running server (stop it after the flight), None without ``--live``.
    """
    if port is None:
        return None
    feed = LiveFeed()
    for k, flight in enumerate(flights):
        label = flight.label.strip().rstrip(":") or f"vehicle {k + 1}"
        feed.add_vehicle(label, window=lambda flight=flight: metrics_window(flight.mission))
        flight.live, flight.live_label = feed, label
    server = LiveServer(feed, port).start()
    print(f"gcs: live page on {server.url} (read-only)", file=sys.stderr, flush=True)
    return server
