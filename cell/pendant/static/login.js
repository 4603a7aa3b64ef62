// Login page: POST /api/login (same origin, JSON), then to the pendant. No token yet: the server
// checks the Origin of the login and issues the session's CSRF token with it.
"use strict";

document.getElementById("login-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const msg = document.getElementById("login-message");
  const btn = document.getElementById("login-submit");
  btn.disabled = true;
  msg.textContent = "Logging in…";
  msg.className = "message";
  try {
    const r = await fetch("/api/login", {
      method: "POST", headers: {"Content-Type": "application/json"}, credentials: "same-origin",
      body: JSON.stringify({user: document.getElementById("login-user").value,
                            password: document.getElementById("login-password").value})});
    const data = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(data.message || ("login failed (" + r.status + ")"));
    window.location.assign("/");
  } catch (e) {
    msg.textContent = e.message;
    msg.className = "message error";
    document.getElementById("login-password").value = "";
  } finally {
    btn.disabled = false;
  }
});
