// A stand-in for Flamenco Manager's job compiler and its workers, to test a job type script in
// Node (the Manager's Go modules cannot be fetched here).
//
//   node tests/flamenco_harness.js SCRIPT.js SETTINGS.json [--run] [--parallel N]
//
// The script runs in a fresh context holding only the globals Flamenco 3 documents for job
// compiler scripts (author.Task / author.Command, frameChunker, path, print, alert,
// formatTimestampLocal); it is first checked for what the Manager's embedded engine (goja) does
// not run here: modules, async code, Node's objects. Settings are filled and checked from the
// script's JOB_TYPE as the Manager does (defaults, required, choices, types). compileJob(job)
// builds the tasks; they are printed as JSON on stdout. With --run, the tasks' `exec` commands
// are run for real, N at a time (default 2), each only after its dependencies succeeded, with
// the worker's environment less PYTHONPATH (Flamenco's exec sets none); a failed task stops the
// job: no new task starts, the ones left are "cancelled", and the exit status is 1.
"use strict";

const fs = require("fs");
const vm = require("vm");
const nodePath = require("path");
const { spawn } = require("child_process");

const NOT_IN_GOJA = [
    [/^\s*(import|export)\b/m, "ES modules (import/export)"],
    [/\brequire\s*\(/, "require()"],
    [/\basync\b|\bawait\b/, "async functions"],
    [/\bPromise\b|\bsetTimeout\b|\bsetInterval\b/, "promises and timers"],
    [/\bprocess\.|\bconsole\.|\bBuffer\b|\b__dirname\b/, "Node's own objects"],
    [/\?\.|\?\?/, "optional chaining and ??"],
    [/function\s*\*|\byield\b/, "generators"],
];

function fail(message) {
    process.stderr.write(`flamenco harness: ${message}\n`);
    process.exit(2);
}

function explodeFrames(text) {
    const frames = new Set();
    for (const part of String(text).replace(/\.\./g, "-").split(",")) {
        const ends = part.split("-").map((s) => s.trim());
        if (ends.length > 2 || ends.some((s) => !/^\d+$/.test(s))) {
            throw `invalid range "${text}": ${part}`;
        }
        const first = parseInt(ends[0], 10);
        const last = parseInt(ends[ends.length - 1], 10);
        for (let f = first; f <= last; f++) frames.add(f);
    }
    return Array.from(frames).sort((a, b) => a - b);
}

// Consecutive frames as "A-B"; a run of two written "A,B", as Flamenco writes it.
function mergeFrames(frames) {
    const parts = [];
    let start = frames[0];
    for (let i = 1; i <= frames.length; i++) {
        if (i < frames.length && frames[i] == frames[i - 1] + 1) continue;
        const end = frames[i - 1];
        if (end == start) parts.push(`${start}`);
        else if (end == start + 1) parts.push(`${start}`, `${end}`);
        else parts.push(`${start}-${end}`);
        start = frames[i];
    }
    return parts.join(",");
}

function frameChunker(text, size) {
    if (!(size >= 1)) throw `invalid chunk size, must be positive number: ${size}`;
    const frames = explodeFrames(text);
    if (!frames.length) throw `invalid range "${text}": empty range`;
    const chunks = [];
    for (let i = 0; i < frames.length; i += size) chunks.push(mergeFrames(frames.slice(i, i + size)));
    return chunks;
}

const flamencoPath = {
    join: (...parts) => nodePath.posix.join(...parts.map((p) => String(p).replace(/\\/g, "/"))),
    basename: (p) => nodePath.posix.basename(String(p)),
    dirname: (p) => nodePath.posix.dirname(String(p)),
    stem: (p) => nodePath.posix.parse(String(p)).name,
};

function makeAuthor() {
    return {
        Task(name, type) {
            return {
                name, type, commands: [], dependencies: [],
                addCommand(cmd) { this.commands.push(cmd); },
                addDependency(task) { this.dependencies.push(task); },
            };
        },
        Command(name, parameters) { return { name, parameters }; },
    };
}

function fillSettings(jobType, given) {
    const settings = Object.assign({}, given);
    for (const s of jobType.settings) {
        if (settings[s.key] === undefined && s.default !== undefined) settings[s.key] = s.default;
        const v = settings[s.key];
        if (v === undefined || v === "") {
            if (s.required) fail(`setting "${s.key}" is required`);
            continue;
        }
        const ok = { string: typeof v == "string", bool: typeof v == "boolean",
                     int32: Number.isInteger(v), float: typeof v == "number" }[s.type];
        if (!ok) fail(`setting "${s.key}" must be ${s.type}, got ${JSON.stringify(v)}`);
        if (s.choices && !s.choices.includes(v)) fail(`setting "${s.key}" must be one of ${s.choices}`);
    }
    for (const key of Object.keys(given)) {
        if (!jobType.settings.some((s) => s.key == key)) fail(`unknown setting "${key}"`);
    }
    return settings;
}

function compile(scriptPath, given) {
    const source = fs.readFileSync(scriptPath, "utf8");
    const code = source.replace(/\/\/.*$/gm, "").replace(/\/\*[\s\S]*?\*\//g, "");
    for (const [pattern, what] of NOT_IN_GOJA) {
        if (pattern.test(code)) fail(`${scriptPath} uses ${what}, which Flamenco's engine does not run`);
    }
    const log = (...args) => process.stderr.write(args.map(String).join(" ") + "\n");
    const context = vm.createContext({
        author: makeAuthor(), frameChunker, path: flamencoPath, print: log, alert: log,
        formatTimestampLocal: (d) => d.toISOString().replace(/[-:]/g, "").slice(0, 15),
    });
    vm.runInContext(source, context, { filename: scriptPath });
    const jobType = vm.runInContext("typeof JOB_TYPE == 'undefined' ? null : JOB_TYPE", context);
    const compileJob = vm.runInContext("typeof compileJob == 'undefined' ? null : compileJob", context);
    if (!jobType || !Array.isArray(jobType.settings)) fail("the script defines no JOB_TYPE with settings");
    if (typeof compileJob != "function") fail("the script defines no compileJob(job)");
    const job = {
        name: "harness job", type: nodePath.basename(scriptPath, ".js"), priority: 50,
        created: new Date(), metadata: {}, settings: fillSettings(jobType, given), tasks: [],
        addTask(task) { this.tasks.push(task); },
    };
    try {
        compileJob(job);
    } catch (err) {
        fail(`compileJob: ${err}`);
    }
    return job;
}

function describe(job) {
    return job.tasks.map((t) => ({
        name: t.name, type: t.type,
        dependencies: t.dependencies.map((d) => d.name),
        commands: t.commands.map((c) => ({ name: c.name, parameters: c.parameters })),
    }));
}

function runCommand(cmd, env) {
    return new Promise((resolve) => {
        if (cmd.name != "exec") {
            resolve({ code: -1, log: `command ${cmd.name} is not run by this harness` });
            return;
        }
        const child = spawn(cmd.parameters.exe, cmd.parameters.args || [], { env, stdio: ["ignore", "pipe", "pipe"] });
        let log = "";
        child.stdout.on("data", (d) => { log += d; });
        child.stderr.on("data", (d) => { log += d; });
        child.on("error", (err) => resolve({ code: -1, log: log + String(err) }));
        child.on("close", (code, signal) => resolve({ code: code === null ? -1 : code, signal, log }));
    });
}

async function runJob(job, parallel) {
    const env = Object.assign({}, process.env);
    delete env.PYTHONPATH;
    const state = new Map(job.tasks.map((t) => [t, { status: "queued" }]));
    const t0 = Date.now();
    let failed = false;
    let running = 0;
    await new Promise((done) => {
        const pump = () => {
            if (!failed) {
                for (const task of job.tasks) {
                    if (running >= parallel) break;
                    const st = state.get(task);
                    if (st.status != "queued") continue;
                    if (!task.dependencies.every((d) => state.get(d).status == "completed")) continue;
                    st.status = "active";
                    st.started = (Date.now() - t0) / 1000;
                    running++;
                    (async () => {
                        let log = "";
                        let code = 0;
                        for (const cmd of task.commands) {
                            const res = await runCommand(cmd, env);
                            log += res.log;
                            code = res.code;
                            if (code != 0) break;
                        }
                        st.ended = (Date.now() - t0) / 1000;
                        st.status = code == 0 ? "completed" : "failed";
                        st.exit = code;
                        st.log = log;
                        if (code != 0) failed = true;
                        running--;
                        pump();
                    })();
                }
            }
            if (running == 0) {
                for (const st of state.values()) if (st.status == "queued") st.status = failed ? "cancelled" : "blocked";
                done();
            }
        };
        pump();
    });
    return job.tasks.map((t) => Object.assign({ name: t.name }, state.get(t)));
}

async function main() {
    const argv = process.argv.slice(2);
    const positional = argv.filter((a, i) => !a.startsWith("--") && argv[i - 1] != "--parallel");
    if (positional.length != 2) fail("usage: flamenco_harness.js SCRIPT.js SETTINGS.json [--run] [--parallel N]");
    const given = JSON.parse(fs.readFileSync(positional[1], "utf8"));
    const job = compile(positional[0], given);
    const out = { settings: job.settings, tasks: describe(job) };
    if (argv.includes("--run")) {
        const at = argv.indexOf("--parallel");
        out.results = await runJob(job, at >= 0 ? parseInt(argv[at + 1], 10) : 2);
        out.ok = out.results.every((r) => r.status == "completed");
    }
    process.stdout.write(JSON.stringify(out, null, 1) + "\n");
    process.exitCode = out.ok === false ? 1 : 0;
}

main();
