// HTTP client of the participant API (docs/protocol.md, "Participant flow").
// Network failures, timeouts and server errors (5xx) are retried with the same request until they
// succeed; the caller is told so that it can say "Connection problem, retrying…". Client errors
// (4xx) are thrown as ApiError for the flow to handle. Retry delays are jittered (common/backoff.js).

import { jitter } from "/web/common/backoff.js";

const RETRY_DELAYS_MS = [500, 1000, 2000, 4000, 5000];
const REQUEST_TIMEOUT_MS = 15000;

export class ApiError extends Error {
  constructor(status, code, message) {
    super(message || `HTTP ${status}`);
    this.name = "ApiError";
    this.status = status;
    this.code = code;
  }
}

function sleep(ms) {
  return new Promise((resolve) => setTimeout(resolve, ms));
}

async function readError(response) {
  let code = null;
  let message = null;
  try {
    const body = await response.json();
    const detail = body?.detail;
    if (detail && typeof detail === "object" && !Array.isArray(detail)) {
      code = detail.code ?? null;
      message = detail.message ?? null;
    } else if (typeof detail === "string") {
      message = detail;
    }
  } catch {
    /* not JSON */
  }
  return new ApiError(response.status, code, message);
}

/**
 * createApi(token, { onRetrying(attempt), onRecovered() })
 * returns { getState(), post(action, body) }, both resolving to the participant state.
 */
export function createApi(token, { onRetrying = () => {}, onRecovered = () => {} } = {}) {
  const base = `/api/p/${encodeURIComponent(token)}`;

  async function request(method, path, body) {
    const init = {
      method,
      headers: { Accept: "application/json" },
      cache: "no-store",
      credentials: "same-origin",
    };
    if (body !== undefined) {
      init.headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body); // the same bytes on every retry
    }
    for (let attempt = 0; ; attempt++) {
      let response = null;
      const controller = new AbortController();
      const timer = setTimeout(() => controller.abort(), REQUEST_TIMEOUT_MS);
      try {
        response = await fetch(base + path, { ...init, signal: controller.signal });
      } catch {
        response = null; // network failure or timeout
      } finally {
        clearTimeout(timer);
      }
      if (response && response.status < 500) {
        if (attempt > 0) onRecovered();
        if (response.ok) return response.json();
        throw await readError(response);
      }
      onRetrying(attempt + 1);
      await sleep(jitter(RETRY_DELAYS_MS[Math.min(attempt, RETRY_DELAYS_MS.length - 1)]));
    }
  }

  return {
    getState: () => request("GET", "/state"),
    post: (action, body) => request("POST", `/${action}`, body ?? {}),
  };
}
