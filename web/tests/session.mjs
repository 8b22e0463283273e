// @ts-check
// The frontend in a real browser (Debian's chromium driven by playwright-core), against
// a real `squatwatch up`: logging in with a token, the session cookie's flags, CSRF on
// the page's own writes, a cross-site form refused, logging out.
// Run by scripts/browser-test: node web/tests/session.mjs BASE_URL ADMIN_TOKEN.
import assert from "node:assert/strict";
import { createRequire } from "node:module";

const require = createRequire(import.meta.url);
/** @type {typeof import("playwright-core")} */
const { chromium } = require(/** @type {string} */ (process.env.PLAYWRIGHT_CORE));

const [base, token] = process.argv.slice(2);
assert.ok(base && token, "usage: session.mjs BASE_URL ADMIN_TOKEN");
const url = new URL(base);
// The same server under another site's name: SameSite sees `localhost` and
// `127.0.0.1` as two sites.
const otherSite = `${url.protocol}//localhost:${url.port}`;

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu"],
});
let failed = false;
/**
 * @param {string} name
 * @param {() => Promise<void>} body
 */
async function step(name, body) {
  try {
    await body();
    console.log(`ok   ${name}`);
  } catch (e) {
    failed = true;
    console.log(`FAIL ${name}\n${e instanceof Error ? e.stack : e}`);
    throw e;
  }
}

try {
  const context = await browser.newContext();
  const page = await context.newPage();
  await page.goto(base);

  await step("a new visitor sees the login form and no trips", async () => {
    await page.locator("#login").waitFor({ state: "visible" });
    assert.equal(await page.locator("#whoami").isVisible(), false);
    assert.equal(await page.locator("#trips tbody tr").count(), 0);
  });

  await step("a wrong token is refused with the server's reason", async () => {
    await page.fill("#token", "swt_not-a-token");
    await page.click("#login button[type=submit]");
    await page.locator("#login-error").filter({ hasText: "unknown, revoked or expired" }).waitFor();
    assert.equal(await page.locator("#whoami").isVisible(), false);
  });

  await step("the admin token logs in and the page names the caller", async () => {
    await page.fill("#token", token);
    await page.click("#login button[type=submit]");
    await page.locator("#whoami").waitFor({ state: "visible" });
    assert.match(await page.locator("#who").innerText(), /\(admin\)$/);
    assert.equal(await page.inputValue("#token"), "", "the token field is cleared");
  });

  await step("the session cookie is HttpOnly and SameSite=Strict; scripts see only the CSRF one", async () => {
    const cookies = await context.cookies(base);
    const session = cookies.find((c) => c.name === "sw_session");
    const csrf = cookies.find((c) => c.name === "sw_csrf");
    assert.ok(session && csrf, JSON.stringify(cookies));
    assert.equal(session.httpOnly, true);
    assert.equal(session.sameSite, "Strict");
    assert.equal(session.secure, false, "plain HTTP: not Secure");
    assert.equal(csrf.httpOnly, false);
    assert.equal(csrf.sameSite, "Strict");
    const visible = await page.evaluate(() => document.cookie);
    assert.ok(!visible.includes("sw_session"), visible);
    assert.ok(visible.includes(`sw_csrf=${csrf.value}`), visible);
  });

  await step("the session reads; it writes only with the CSRF token", async () => {
    const statuses = await page.evaluate(async () => {
      const csrf = document.cookie.split("; ").find((c) => c.startsWith("sw_csrf="))?.slice(8) ?? "";
      const read = await fetch("/api/v1/trips");
      const bare = await fetch("/api/v1/jobs/999999/cancel", { method: "POST" });
      const withToken = await fetch("/api/v1/jobs/999999/cancel", {
        method: "POST",
        headers: { "X-CSRF-Token": csrf },
      });
      return [read.status, bare.status, withToken.status];
    });
    // 404: the write reached the handler (there is no such job).
    assert.deepEqual(statuses, [200, 403, 404]);
  });

  await step("a cross-site form POST does not carry the session", async () => {
    const attacker = await context.newPage();
    await attacker.goto(`${otherSite}/`);
    await attacker.setContent(
      `<form method="post" action="${base}/api/v1/jobs/999999/cancel"><button>go</button></form>`,
    );
    const [answer] = await Promise.all([
      attacker.waitForNavigation(),
      attacker.click("button"),
    ]);
    assert.equal(answer?.status(), 401, "no cookie was sent cross-site");
    await attacker.close();
  });

  await step("logging out ends the session: the page shows the form, the API refuses", async () => {
    await page.click("#logout");
    await page.locator("#login").waitFor({ state: "visible" });
    const status = await page.evaluate(async () => (await fetch("/api/v1/session")).status);
    assert.equal(status, 401);
    const left = (await context.cookies(base)).filter((c) => c.value !== "");
    assert.deepEqual(left, [], "the cookies are cleared");
  });
  await context.close();
} finally {
  await browser.close();
}
process.exit(failed ? 1 : 0);
