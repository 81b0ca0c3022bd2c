// k6 load test of the gRPC server-streaming RPC pmg.v1.MotionGenerator/GenerateStream
// (one `stage` message per stage of each sample, then one `done` message).
//
//   k6 run loadtest/grpc_stream.js               # 4 VUs for 15 s against 127.0.0.1:50051
//   PMG_GRPC_ADDR=host:50051 VUS=16 DURATION=1m P95_MS=8000 k6 run loadtest/grpc_stream.js
//
// Environment:
//   PMG_GRPC_ADDR  host:port of the gRPC server (default 127.0.0.1:50051), plaintext
//   VUS            virtual users (default 4)
//   DURATION       test length (default 15s)
//   P95_MS         p95 bound on a whole stream (request to `done`), ms (default 10000)
//   BODY           request body file in the HTTP JSON shape, relative to this
//                  script (default request.json); converted to the proto shape
//   FRAMES, STAGES, STEPS, SAMPLES, GUIDANCE   override those fields of the body
//
// Thresholds: no failed stream (pmg_stream_failed rate == 0), every check passes
// (checks rate == 1), and p95 of the stream duration below P95_MS.
import grpc from 'k6/net/grpc';
import { check } from 'k6';
import { Rate, Trend, Counter } from 'k6/metrics';

const ADDR = __ENV.PMG_GRPC_ADDR || '127.0.0.1:50051';
const VUS = parseInt(__ENV.VUS || '4', 10);
const DURATION = __ENV.DURATION || '15s';
const P95_MS = parseFloat(__ENV.P95_MS || '10000');
const METHOD = 'pmg.v1.MotionGenerator/GenerateStream';

const client = new grpc.Client();
// Paths are relative to this script: the proto root is the repository's proto/.
client.load(['../proto'], 'pmg/v1/pmg.proto');

// The HTTP body shape ([[x, y, z] x 22] per keyframe) to the proto shape (66 floats).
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
const request = {
  text: body.text,
  frames: body.frames,
  keyframes: (body.keyframes || []).map((k) => ({ frame: k.frame, joints: k.joints.flat() })),
};
for (const f of ['stages', 'steps', 'guidance', 'samples']) {
  if (body[f] !== undefined) request[f] = body[f];
}
if (body.seed !== undefined) request.seed = String(body.seed); // uint64: a JSON string
const samples = body.samples || 1;

const streamFailed = new Rate('pmg_stream_failed');
const streamDuration = new Trend('pmg_stream_duration', true);
const firstStage = new Trend('pmg_stream_first_stage', true);
const stageMessages = new Counter('pmg_stream_stage_messages');

export const options = {
  scenarios: {
    generate_stream: { executor: 'constant-vus', vus: VUS, duration: DURATION, gracefulStop: '30s' },
  },
  thresholds: {
    pmg_stream_failed: ['rate==0'],
    checks: ['rate==1'],
    pmg_stream_duration: [`p(95)<${P95_MS}`],
  },
  summaryTrendStats: ['avg', 'min', 'med', 'p(90)', 'p(95)', 'p(99)', 'max'],
};

// The first few failures of each VU are logged, not thousands.
let warnings = 0;
function warn(message) {
  warnings += 1;
  if (warnings <= 3) console.warn(warnings === 3 ? `${message} (further failures of this VU not logged)` : message);
}

let connected = false;

export default function () {
  if (!connected) {
    client.connect(ADDR, { plaintext: true, timeout: '10s' });
    connected = true;
  }
  const started = Date.now();
  const stages = [];
  let done = null;
  let error = null;

  const stream = new grpc.Stream(client, METHOD, { timeout: '300s' });
  stream.on('data', (message) => {
    if (message.stage) {
      if (stages.length === 0) firstStage.add(Date.now() - started);
      stages.push(message.stage);
      stageMessages.add(1);
    } else if (message.done) {
      done = message.done;
    }
  });
  // Accounted once, whether the stream ends with 'end', with 'error', or both.
  let finished = false;
  const finish = () => {
    if (finished) return;
    finished = true;
    const failed = error !== null || done === null;
    streamFailed.add(failed);
    if (error) {
      warn(`${METHOD}: ${error.code} ${error.message}`);
    } else {
      streamDuration.add(Date.now() - started);
    }
    const perSample = done && done.samples && done.samples[0] ? (done.samples[0].stages || []).length : 0;
    check(done, {
      'stream ended with done': (d) => !failed && d !== null,
      'all samples': (d) => d !== null && (d.samples || []).length === samples,
      'frames x 66 joint floats': (d) =>
        d !== null && (d.samples || []).length > 0 &&
        d.samples.every((s) => (s.joints || []).length === body.frames * 66),
      'a stage message per stage and sample': () => perSample > 0 && stages.length === perSample * samples,
      'stage messages name their stage': () =>
        stages.length > 0 &&
        stages.every((s) => s.stage >= 1 && s.stage <= s.stages && (s.joints || []).length === (s.frames || []).length * 66),
    });
  };
  stream.on('error', (e) => {
    error = e;
    finish();
  });
  stream.on('end', finish);
  // Server streaming: one request message, then close the sending side.
  stream.write(request);
  stream.end();
}
