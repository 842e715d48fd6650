-- wrk script for POST /v1/predict (and the baseline app's POST /predict: same body).
-- wrk comes from Debian's `wrk` package (wrk 4.1, LuaJIT).
--
--   wrk -t1 -c2 -d30s --latency -s bench/wrk/predict.lua http://127.0.0.1:PORT/v1/predict
--
-- Bodies: WRK_BODIES names a file with one JSON request body per line (bench/bench_service.py
-- writes perturbed 10 x 15 DH matrices there); the requests are formatted once, in init(),
-- and sent in turn. Without WRK_BODIES every request carries the nominal trajectory below.
-- done() prints one line "WRK_JSON {...}" with the run's figures, which the bench parses.

local nominal = '{"dh":[' ..
  '[90.0,-28.4,89.82,58.67,-90.0,-179.99,89.2,109.4,94.75,82.5,425.0,392.0,90.0,90.0,-90.0],' ..
  '[90.0,-28.4,89.82,58.67,-70.0,-179.99,89.2,109.4,94.75,82.5,425.0,392.0,90.0,90.0,-90.0],' ..
  '[90.0,-28.4,89.82,58.67,-50.0,-179.99,89.2,109.4,94.75,82.5,425.0,392.0,90.0,90.0,-90.0],' ..
  '[90.0,-28.4,89.82,58.67,-30.0,-179.99,89.2,109.4,94.75,82.5,425.0,392.0,90.0,90.0,-90.0],' ..
  '[90.0,-28.4,89.82,58.67,-10.0,-179.99,89.2,109.4,94.75,82.5,425.0,392.0,90.0,90.0,-90.0],' ..
  '[90.0,-28.4,89.82,58.67,10.0,-179.99,89.2,109.4,94.75,82.5,425.0,392.0,90.0,90.0,-90.0],' ..
  '[90.0,-28.4,89.82,58.67,30.0,-179.99,89.2,109.4,94.75,82.5,425.0,392.0,90.0,90.0,-90.0],' ..
  '[90.0,-28.4,89.82,58.67,50.0,-179.99,89.2,109.4,94.75,82.5,425.0,392.0,90.0,90.0,-90.0],' ..
  '[90.0,-28.4,89.82,58.67,70.0,-179.99,89.2,109.4,94.75,82.5,425.0,392.0,90.0,90.0,-90.0],' ..
  '[90.0,-28.4,89.82,58.67,90.0,-179.99,89.2,109.4,94.75,82.5,425.0,392.0,90.0,90.0,-90.0]]}'

local requests = {}
local next_request = 1

function init(args)
  local bodies = {}
  local path = os.getenv("WRK_BODIES")
  if path and path ~= "" then
    local file = assert(io.open(path, "r"))
    for line in file:lines() do
      if line ~= "" then bodies[#bodies + 1] = line end
    end
    file:close()
  end
  if #bodies == 0 then bodies[1] = nominal end
  local headers = {["Content-Type"] = "application/json"}
  for i, body in ipairs(bodies) do
    requests[i] = wrk.format("POST", nil, headers, body)
  end
end

function request()
  local r = requests[next_request]
  next_request = next_request % #requests + 1
  return r
end

function done(summary, latency, requests_)
  local e = summary.errors
  print(string.format(
    'WRK_JSON {"requests":%d,"duration_us":%d,"bytes":%d,' ..
    '"errors":{"connect":%d,"read":%d,"write":%d,"status":%d,"timeout":%d},' ..
    '"latency_us":{"p50":%d,"p90":%d,"p99":%d,"max":%d,"mean":%.1f}}',
    summary.requests, summary.duration, summary.bytes,
    e.connect, e.read, e.write, e.status, e.timeout,
    latency:percentile(50), latency:percentile(90), latency:percentile(99),
    latency.max, latency.mean))
end
