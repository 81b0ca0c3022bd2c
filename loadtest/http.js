// k6 load test of POST /v1/generate (JSON, or Server-Sent Events with STREAM=1).
//
//   k6 run loadtest/http.js                      # 4 VUs for 15 s against 127.0.0.1:8080
//   PMG_URL=http://host:8080 VUS=16 DURATION=1m P95_MS=8000 k6 run loadtest/http.js
//   RATE=5 DURATION=2m k6 run loadtest/http.js   # open model: 5 requests/s
//
// Environment:
//   PMG_URL    base URL of the service (default http://127.0.0.1:8080)
//   VUS        virtual users (default 4); with RATE, the pre-allocated VUs
//   DURATION   test length (default 15s)
//   RATE       requests per second (constant arrival rate) instead of closed-loop VUs
//   P95_MS     p95 bound on the request duration, ms (default 10000)
//   STREAM     1: ask for text/event-stream and check the stage events
//   BODY       request body file, relative to this script (default request.json)
//   FRAMES, STAGES, STEPS, SAMPLES, GUIDANCE   override those fields of the body
//
// Thresholds: no failed request (http_req_failed rate == 0), every check passes
// (checks rate == 1), and p95 of generate requests below P95_MS.
import http from 'k6/http';
import { check, fail } from 'k6';
import { Trend } from 'k6/metrics';

const BASE = (__ENV.PMG_URL || 'http://127.0.0.1:8080').replace(/\/$/, '');
const VUS = parseInt(__ENV.VUS || '4', 10);
const DURATION = __ENV.DURATION || '15s';
const RATE = __ENV.RATE ? parseFloat(__ENV.RATE) : 0;
const P95_MS = parseFloat(__ENV.P95_MS || '10000');
const STREAM = ['1', 'true', 'yes'].includes((__ENV.STREAM || '').toLowerCase());

const body = JSON.parse(open(__ENV.BODY || './request.json'));
for (const [name, field, parse] of [
  ['FRAMES', 'frames', (v) => parseInt(v, 10)],
  ['STAGES', 'stages', (v) => parseInt(v, 10)],
  ['STEPS', 'steps', (v) => parseInt(v, 10)],
  ['SAMPLES', 'samples', (v) => parseInt(v, 10)],
  ['GUIDANCE', 'guidance', parseFloat],
]) {
  if (__ENV[name]) body[field] = parse(__ENV[name]);
}
const payload = JSON.stringify(body);
const samples = body.samples || 1;

// The server's own timings (response "timings"), as trends.
const serverTotal = new Trend('pmg_server_total_ms', true);
const serverQueue = new Trend('pmg_server_queue_ms', true);
const serverText = new Trend('pmg_server_text_ms', true);
const serverStages = new Trend('pmg_server_stages_ms', true);

const scenario = RATE > 0
  ? {
      executor: 'constant-arrival-rate',
      rate: RATE,
      timeUnit: '1s',
      duration: DURATION,
      preAllocatedVUs: VUS,
      maxVUs: VUS * 4,
    }
  : { executor: 'constant-vus', vus: VUS, duration: DURATION, gracefulStop: '30s' };

export const options = {
  scenarios: { generate: scenario },
  thresholds: {
    http_req_failed: ['rate==0'],
    checks: ['rate==1'],
    'http_req_duration{name:generate}': [`p(95)<${P95_MS}`],
  },
  summaryTrendStats: ['avg', 'min', 'med', 'p(90)', 'p(95)', 'p(99)', 'max'],
};

// The first few failures of each VU are logged, not thousands.
let warnings = 0;
function warn(message) {
  warnings += 1;
  if (warnings <= 3) console.warn(warnings === 3 ? `${message} (further failures of this VU not logged)` : message);
}

export function setup() {
  const ready = http.get(`${BASE}/readyz`, { tags: { name: 'readyz' } });
  if (ready.status !== 200) {
    fail(`${BASE}/readyz answered ${ready.status}: ${ready.body}`);
  }
  const model = http.get(`${BASE}/v1/model`, { tags: { name: 'model' } });
  const info = model.status === 200 ? model.json() : {};
  const stages = body.stages || (info.defaults && info.defaults.stages) || 0;
  console.log(`pmg ${info.model_id || '?'} at ${BASE}: ${body.frames} frames, ${stages} stages, ` +
    `${samples} sample(s), ${STREAM ? 'SSE' : 'JSON'}`);
  return { stages };
}

function recordTimings(response) {
  const t = response && response.timings;
  if (!t) return;
  serverTotal.add(t.total_ms);
  serverQueue.add(t.queue_ms);
  serverText.add(t.text_ms);
  serverStages.add((t.stage_ms || []).reduce((a, b) => a + b, 0));
}

function checkMotion(response, stages) {
  const all = response && Array.isArray(response.samples) ? response.samples : [];
  const each = (f) => all.length > 0 && all.every(f);
  return check(all, {
    'all samples': (ss) => ss.length === samples,
    'frames x 22 x 3 joints': () => each((s) =>
      Array.isArray(s.joints) && s.joints.length === body.frames &&
      s.joints.every((p) => p.length === 22 && p.every((j) => j.length === 3 && j.every(Number.isFinite)))),
    'every stage reported': () => each((s) => !stages || (s.stages || []).length === stages),
    'every keyframe reported': () => each((s) => (s.keyframes || []).length === (body.keyframes || []).length),
  });
}

// SSE body: "event: NAME\ndata: JSON\n\n" blocks (keep-alive comments start with ':').
function parseEvents(text) {
  const events = [];
  for (const block of text.split(/\r?\n\r?\n/)) {
    let name = 'message';
    const data = [];
    for (const line of block.split(/\r?\n/)) {
      if (line.startsWith('event:')) name = line.slice(6).trim();
      else if (line.startsWith('data:')) data.push(line.slice(5).replace(/^ /, ''));
    }
    if (data.length) events.push({ name, data: JSON.parse(data.join('\n')) });
  }
  return events;
}

export default function (ctx) {
  const headers = { 'Content-Type': 'application/json' };
  if (STREAM) headers.Accept = 'text/event-stream';
  const res = http.post(`${BASE}/v1/generate`, payload, {
    headers,
    tags: { name: 'generate' },
    timeout: '300s',
  });
  const ok = check(res, { 'status 200': (r) => r.status === 200 });
  if (!ok) {
    warn(`generate: ${res.status} ${String(res.body).slice(0, 300)}`);
    return;
  }
  if (!STREAM) {
    const response = res.json();
    recordTimings(response);
    checkMotion(response, ctx.stages);
    return;
  }
  let events = [];
  try {
    events = parseEvents(res.body);
  } catch (e) {
    check(null, { 'event stream parses': () => false });
    warn(`generate: unreadable event stream: ${e}`);
    return;
  }
  const done = events.filter((e) => e.name === 'done');
  check(events, {
    'no error event': (ev) => !ev.some((e) => e.name === 'error'),
    'one done event, last': (ev) => done.length === 1 && ev[ev.length - 1].name === 'done',
    'a stage event per stage and sample': (ev) =>
      !ctx.stages || ev.filter((e) => e.name === 'stage').length === ctx.stages * samples,
  });
  if (done.length === 1) {
    recordTimings(done[0].data);
    checkMotion(done[0].data, ctx.stages);
  }
}
