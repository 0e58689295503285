using System;
using System.Collections.Generic;
using System.Linq;
using System.Threading;
using Comanip.Headset.Protocol;

namespace Comanip.Headset.Headless
{
    /// <summary>
    /// A headset with no Unity: the package's protocol layer (HeadsetLink, HeadsetView, the codec,
    /// AlignmentCollector) on the libzmq transport, with a main loop at a headset's frame rate that
    /// does what ComanipHeadsetClient.Update does. It answers every survey and TLX prompt (seeded
    /// choices), aligns when the server asks, keeps its own clock estimate, and leaves with goodbye
    /// once the session has ended. tests/test_unity_headless.py runs it against `comanip serve` and
    /// the simulated gateway and reads the lines it prints. Exit 0 when the session ended and every
    /// answer was accepted; 1 otherwise.
    ///
    ///   mono HeadlessHeadset.exe --stream-port N --request-port N [--host 127.0.0.1]
    ///        [--client-id headset-unity] [--speed S] [--seed K] [--timeout-s T]
    /// </summary>
    public static class HeadlessHeadset
    {
        private const int FrameMs = 14; // ~72 frames per second, the Quest's

        public static int Main(string[] argv)
        {
            var args = Args(argv);
            string host = Get(args, "host", "127.0.0.1");
            string clientId = Get(args, "client-id", "headset-unity");
            double speed = double.Parse(Get(args, "speed", "1"), System.Globalization.CultureInfo.InvariantCulture);
            var rng = new Random(int.Parse(Get(args, "seed", "1")));
            double timeoutS = double.Parse(Get(args, "timeout-s", "900"), System.Globalization.CultureInfo.InvariantCulture);
            // The run's one clock (protocols/timebase.py): speed x the monotonic clock, as every other process of the run.
            Func<long> clock = speed == Math.Floor(speed)
                ? (Func<long>)(() => MonotonicClock.NowNs() * (long)speed)
                : () => (long)(MonotonicClock.NowNs() * speed);

            var link = new HeadsetLink(new HeadsetLinkOptions { ClientId = clientId, Software = "comanip-unity-headless 0.1.0" }, clock);
            var view = new HeadsetView();
            var answered = new HashSet<string>();
            var counts = new Dictionary<string, int>();
            Action<string> count = k => counts[k] = (counts.ContainsKey(k) ? counts[k] : 0) + 1;
            bool ended = false;
            int refusedAnswers = 0;
            string lastState = null;

            view.SurveyPrompt += p =>
            {
                if (!answered.Add(p.PromptId))
                    return;
                var answers = new Dictionary<string, long>();
                foreach (var item in p.Items)
                    answers[item.Id] = rng.Next(1, item.Scale == SurveyPromptMsg.ItemsItem.ScaleValues.Likert5 ? 6 : 8);
                link.Submit("survey_answer", new SurveyAnswerMsg { PromptId = p.PromptId, Questionnaire = p.Questionnaire, Answers = answers });
                Say("survey " + p.Questionnaire + " prompt " + p.PromptId + ": answered " + answers.Count + " items");
            };
            view.TlxPrompt += p =>
            {
                if (!answered.Add(p.PromptId))
                    return;
                Func<long> rating = () => 5L * rng.Next(0, 21);
                var answer = new TlxAnswerMsg
                {
                    PromptId = p.PromptId, SetIndex = p.SetIndex,
                    Ratings = new TlxAnswerMsg.RatingsFields
                    {
                        Mental = rating(), Physical = rating(), Temporal = rating(),
                        Performance = rating(), Effort = rating(), Frustration = rating(),
                    },
                    PairwiseChoices = p.Weighted ? p.Pairs.Select(pair => pair[rng.Next(pair.Count)]).ToList() : new List<string>(),
                };
                link.Submit("tlx_answer", answer);
                Say("tlx prompt " + p.PromptId + " (set " + p.SetIndex + "): answered");
            };
            view.SessionState += s =>
            {
                if (s.State != lastState)
                    Say("state " + s.State + (s.TaskIndex.HasValue ? " task " + (s.TaskIndex + 1) + "/" + s.NTasks : ""));
                lastState = s.State;
                ended |= s.State == "ended";
            };
            view.ServerClockOffset += m =>
            {
                if (m.Peer != clientId)
                    return; // the gateway's estimates come on the same topic
                count("server_clock");
                Say("server's estimate: headset - server = " + m.OffsetNs + " ns (delay " + m.DelayNs + " ns)");
            };
            view.Go += (text, t) => count("go");
            view.PauseCountdown += (text, left) => count("pause");
            view.LiveCmoPose += pose => count("cmo_pose");
            view.GoalCmo += (visible, pose, goal) => count("task_goal");

            var transport = new LibZmqHeadsetTransport(link, host, int.Parse(args["stream-port"]), int.Parse(args["request-port"]), clock);
            transport.Start();
            var alignment = new AlignmentCollector();
            var deadline = DateTime.UtcNow.AddSeconds(timeoutS);
            long lastTimerNs = 0;
            try
            {
                while (!(ended && link.PendingAnswers == 0))
                {
                    if (DateTime.UtcNow > deadline)
                    {
                        Say("gave up: no end of session after " + timeoutS + " s");
                        return 1;
                    }
                    Thread.Sleep(FrameMs);
                    long now = clock();
                    link.MainThreadBeat(now);
                    LinkEvent ev;
                    while (link.TryDequeueEvent(out ev))
                    {
                        switch (ev.Kind)
                        {
                            case LinkEventKind.Connected:
                                count("connected");
                                Say("connected: " + ev.Detail + ", session " + ev.Welcome.SessionId);
                                break;
                            case LinkEventKind.Disconnected:
                                count("disconnected");
                                Say("disconnected: " + ev.Detail);
                                break;
                            case LinkEventKind.Refused:
                                Say("refused: " + ev.Detail);
                                break;
                            case LinkEventKind.ClockEstimated:
                                count("clock");
                                Say("clock: server - headset = " + ev.Clock.OffsetNs + " ns (delay " + ev.Clock.DelayNs + " ns, " + ev.Clock.Samples + " samples)");
                                break;
                            case LinkEventKind.AnswerAcked:
                                if (!ev.Ok)
                                    refusedAnswers++;
                                Say("ack " + ev.AnswerType + " #" + ev.AnswerId + ": " + (ev.Ok ? "ok" : "refused: " + ev.Detail));
                                break;
                            case LinkEventKind.AlignmentResult:
                                if (ev.Ok)
                                {
                                    Say("alignment accepted: rms " + ev.Alignment.RmsResidualM + " m");
                                }
                                else if (ev.Detail.StartsWith("alignment_needed", StringComparison.Ordinal))
                                {
                                    Say("alignment asked for");
                                    if (view.LatestCmoPose != null)
                                    {
                                        // Touch the four corners: here the headset's space is the tracking world itself.
                                        alignment.Clear();
                                        foreach (Vec3d corner in AlignmentCollector.CmoCorners(1.37, 0.55))
                                        {
                                            Vec3d p = ProtocolFrames.FromMsg(view.LatestCmoPose.Pose).TransformPoint(corner);
                                            alignment.Add(p, ProtocolFrames.PositionToUnity(p));
                                        }
                                        link.Submit("alignment_points", alignment.Build());
                                    }
                                }
                                else
                                {
                                    Say("alignment refused: " + ev.Detail);
                                }
                                break;
                            case LinkEventKind.Rejected:
                                count("rejected");
                                Say("rejected a frame: " + ev.Detail);
                                break;
                        }
                    }
                    foreach (Envelope env in link.Stream.Drain())
                        view.Dispatch(env, now);
                    view.Tick(now);
                    if (view.TimerRunning && now - lastTimerNs > 1000000000L)
                    {
                        lastTimerNs = now;
                        count("timer");
                    }
                    string error = transport.TakeError();
                    if (error != null)
                        Say("transport error: " + error);
                }
            }
            finally
            {
                transport.Dispose();
            }
            Say("done: goodbye " + (link.GoodbyeAcked ? "acked" : "not acked") + "; " + string.Join(", ",
                counts.OrderBy(kv => kv.Key, StringComparer.Ordinal).Select(kv => kv.Key + " " + kv.Value))
                + "; answers refused " + refusedAnswers + "; sends dropped " + transport.SendsDropped
                + "; rejected " + (link.RequestInbox.RejectedTotal + link.StreamInbox.RejectedTotal));
            return refusedAnswers == 0 && link.GoodbyeAcked ? 0 : 1;
        }

        private static void Say(string line)
        {
            Console.Out.WriteLine("headless: " + line);
            Console.Out.Flush();
        }

        private static Dictionary<string, string> Args(string[] argv)
        {
            var d = new Dictionary<string, string>();
            for (int i = 0; i + 1 < argv.Length; i += 2)
            {
                if (!argv[i].StartsWith("--", StringComparison.Ordinal))
                    throw new ArgumentException("expected --name value, got " + argv[i]);
                d[argv[i].Substring(2)] = argv[i + 1];
            }
            return d;
        }

        private static string Get(Dictionary<string, string> args, string name, string fallback)
        {
            string v;
            return args.TryGetValue(name, out v) ? v : fallback;
        }
    }
}
