using System;
using System.Collections.Generic;
using System.Linq;
using Comanip.Headset.Protocol;
using NUnit.Framework;

namespace Comanip.Headset.Tests
{
    /// <summary>
    /// Drives the link state machine against a scripted server that speaks the real wire format
    /// (its frames come from the same codec), on a hand-advanced clock.
    /// </summary>
    [TestFixture]
    public class HeadsetLinkTests
    {
        private const long Ms = 1000000L;

        private sealed class Harness
        {
            public long Now = 1000 * Ms;
            public long ServerOffsetNs;
            public readonly HeadsetLink Link;
            public readonly MessageEncoder Server;

            public Harness(HeadsetLinkOptions options = null)
            {
                Link = new HeadsetLink(options ?? new HeadsetLinkOptions(), () => Now);
                Server = new MessageEncoder(() => Now + ServerOffsetNs);
            }

            public List<Envelope> Sent()
            {
                var list = new List<Envelope>();
                byte[] frame;
                while (Link.TryTakeOutgoing(out frame))
                    list.Add(Codec.Decode(frame));
                return list;
            }

            public List<LinkEvent> Events()
            {
                var list = new List<LinkEvent>();
                LinkEvent ev;
                while (Link.TryDequeueEvent(out ev))
                    list.Add(ev);
                return list;
            }

            public void Reply(string type, object payload)
            {
                Link.OnRequestFrame(Server.Encode(type, payload), Now);
            }

            public void Advance(long ns)
            {
                Now += ns;
                Link.Tick(Now);
            }

            public void Welcome(long? version = 1, bool accepted = true, string reason = "")
            {
                Reply("welcome", new WelcomeMsg
                {
                    Accepted = accepted, Version = version, Reason = reason, ServerId = "experiment-server",
                    SessionId = "S-1", HeartbeatIntervalMs = 250,
                });
            }

            /// <summary>Answer every clock_ping in <paramref name="sent"/> with the given one-way delays.</summary>
            public void AnswerPings(IEnumerable<Envelope> sent, long upNs, long downNs)
            {
                foreach (var ping in sent.Where(e => e.Type == "clock_ping"))
                {
                    var p = ping.PayloadAs<ClockPingMsg>();
                    Now += upNs;
                    long t2 = Now + ServerOffsetNs;
                    Now += 10000; // server turnaround
                    long t3 = Now + ServerOffsetNs;
                    Now += downNs;
                    Reply("clock_pong", new ClockPongMsg { PingId = p.PingId, T1Ns = p.T1Ns, T2Ns = t2, T3Ns = t3 });
                }
            }
        }

        private static TlxAnswerMsg Tlx(long mental = 35)
        {
            return new TlxAnswerMsg
            {
                PromptId = "tlx-0", SetIndex = 0, PairwiseChoices = new List<string>(),
                Ratings = new TlxAnswerMsg.RatingsFields { Mental = mental, Physical = 60, Temporal = 40, Performance = 25, Effort = 55, Frustration = 20 },
            };
        }

        [Test]
        public void HelloOffersOurVersionsAndWelcomeMakesTheLinkReady()
        {
            var h = new Harness(new HeadsetLinkOptions { ClientId = "headset-2" });
            h.Link.Connect(h.Now);
            var hello = h.Sent().Single();
            Assert.AreEqual("hello", hello.Type);
            var msg = hello.PayloadAs<HelloMsg>();
            Assert.AreEqual("headset-2", msg.ClientId);
            Assert.AreEqual(ProtocolConstants.SupportedVersions.Min(), msg.MinVersion);
            Assert.AreEqual(ProtocolConstants.SupportedVersions.Max(), msg.MaxVersion);
            Assert.AreEqual(LinkState.AwaitingWelcome, h.Link.State);
            h.Welcome();
            Assert.AreEqual(LinkState.Ready, h.Link.State);
            Assert.AreEqual(1, h.Link.Version);
            Assert.AreEqual("S-1", h.Link.SessionId);
            Assert.AreEqual(LinkEventKind.Connected, h.Events().Single().Kind);
        }

        [Test]
        public void HeartbeatsFollowTheWelcomeInterval()
        {
            var h = new Harness();
            h.Link.Connect(h.Now);
            h.Sent();
            h.Welcome();
            int beats = 0;
            for (int i = 0; i < 100; i++) // 1 s in 10 ms steps, the server acking every heartbeat
            {
                h.Advance(10 * Ms);
                foreach (var e in h.Sent().Where(e => e.Type == "heartbeat"))
                {
                    beats++;
                    Assert.AreEqual("ok", e.PayloadAs<HeartbeatMsg>().Status);
                    h.Reply("ack", new AckMsg { AckSeq = e.Seq, AckType = "heartbeat", Ok = true, Reason = "" });
                }
            }
            Assert.AreEqual(4, beats, "250 ms interval over 1 s");
            Assert.AreEqual(LinkState.Ready, h.Link.State);
        }

        [Test]
        public void ClockBurstFindsTheServerOffsetFromTheLeastDelayedSample()
        {
            var h = new Harness(new HeadsetLinkOptions { ClockBurstSize = 4 });
            h.ServerOffsetNs = 5000 * Ms;
            h.Link.Connect(h.Now);
            h.Sent();
            h.Welcome();
            long[] up = { 9 * Ms, 300000, 4 * Ms, 7 * Ms };   // queueing on the way up...
            long[] down = { 1 * Ms, 300000, 1 * Ms, 2 * Ms }; // ...is asymmetric except in sample 1
            for (int i = 0; i < 4; i++)
            {
                h.Advance(50 * Ms);
                h.AnswerPings(h.Sent(), up[i], down[i]);
            }
            h.Advance(1 * Ms);
            var ev = h.Events().Single(e => e.Kind == LinkEventKind.ClockEstimated);
            Assert.AreEqual(4, ev.Clock.Samples);
            Assert.AreEqual(5000 * Ms, ev.Clock.OffsetNs, "the symmetric sample gives the exact offset");
            Assert.AreEqual(600000, ev.Clock.DelayNs);
            Assert.AreEqual(5000 * Ms, h.Link.ClockOffset.Value.OffsetNs);
        }

        [Test]
        public void ServerPingsAreAnsweredAtOnceWithReceiptAndSendTimes()
        {
            var h = new Harness();
            long rx = h.Now;
            h.Link.OnRequestFrame(h.Server.Encode("clock_ping", new ClockPingMsg { PingId = 9, T1Ns = 123 }), rx);
            var pong = h.Sent().Single().PayloadAs<ClockPongMsg>();
            Assert.AreEqual(9, pong.PingId);
            Assert.AreEqual(123, pong.T1Ns);
            Assert.AreEqual(rx, pong.T2Ns);
            Assert.GreaterOrEqual(pong.T3Ns, pong.T2Ns);
        }

        [Test]
        public void SilenceMeansLossAndUnackedAnswersAreResentAfterTheNextWelcome()
        {
            var h = new Harness();
            h.Link.Connect(h.Now);
            h.Welcome();
            long id = h.Link.Submit("tlx_answer", Tlx());
            h.Advance(1 * Ms);
            var first = h.Sent().Single(e => e.Type == "tlx_answer");
            var hellos = new List<Envelope>();
            for (int i = 0; i < 200 && hellos.Count == 0; i++)
            {
                h.Advance(10 * Ms);
                hellos.AddRange(h.Sent().Where(e => e.Type == "hello"));
            }
            Assert.AreEqual(1, hellos.Count, "silence for 4 heartbeat intervals: hello again");
            Assert.AreEqual(LinkState.AwaitingWelcome, h.Link.State);
            Assert.IsTrue(h.Events().Any(e => e.Kind == LinkEventKind.Disconnected));
            Assert.AreEqual(1, h.Link.PendingAnswers, "the answer is kept");
            h.Welcome();
            var again = h.Sent().Single(e => e.Type == "tlx_answer");
            Assert.Greater(again.Seq, first.Seq, "re-sent under a new seq");
            h.Reply("ack", new AckMsg { AckSeq = first.Seq, AckType = "tlx_answer", Ok = true, Reason = "" });
            Assert.IsFalse(h.Events().Any(e => e.Kind == LinkEventKind.AnswerAcked), "an ack for the lost copy is not this answer's");
            h.Reply("ack", new AckMsg { AckSeq = again.Seq, AckType = "tlx_answer", Ok = true, Reason = "" });
            var acked = h.Events().Single(e => e.Kind == LinkEventKind.AnswerAcked);
            Assert.AreEqual(id, acked.AnswerId);
            Assert.IsTrue(acked.Ok);
            Assert.AreEqual(0, h.Link.PendingAnswers);
        }

        [Test]
        public void ANotWelcomedAckMeansTheServerRestartedAndTriggersANewHello()
        {
            var h = new Harness();
            h.Link.Connect(h.Now);
            h.Welcome();
            h.Link.Submit("tlx_answer", Tlx());
            h.Advance(1 * Ms);
            var sent = h.Sent().Single(e => e.Type == "tlx_answer");
            h.Reply("ack", new AckMsg { AckSeq = sent.Seq, AckType = "tlx_answer", Ok = false, Reason = "not_welcomed: send hello first" });
            Assert.AreEqual(LinkState.AwaitingWelcome, h.Link.State);
            Assert.AreEqual("hello", h.Sent().Single().Type);
            Assert.IsFalse(h.Events().Any(e => e.Kind == LinkEventKind.AnswerAcked), "not a verdict on the answer");
            h.Welcome();
            Assert.AreEqual(1, h.Sent().Count(e => e.Type == "tlx_answer"), "the answer goes again");
        }

        [Test]
        public void ARefusedAnswerIsReportedAndNotResent()
        {
            var h = new Harness();
            h.Link.Connect(h.Now);
            h.Welcome();
            long id = h.Link.Submit("tlx_answer", Tlx());
            h.Advance(1 * Ms);
            var sent = h.Sent().Single(e => e.Type == "tlx_answer");
            h.Reply("ack", new AckMsg { AckSeq = sent.Seq, AckType = "tlx_answer", Ok = false, Reason = "no open tlx_prompt tlx-0" });
            var ev = h.Events().Single(e => e.Kind == LinkEventKind.AnswerAcked);
            Assert.AreEqual(id, ev.AnswerId);
            Assert.IsFalse(ev.Ok);
            StringAssert.Contains("tlx-0", ev.Detail);
            Assert.AreEqual(0, h.Link.PendingAnswers);
        }

        [Test]
        public void AnswersWaitForTheWelcome()
        {
            var h = new Harness();
            h.Link.Submit("survey_answer", new SurveyAnswerMsg { PromptId = "pre", Questionnaire = "pre_study", Answers = new Dictionary<string, long> { { "trustworthy", 5 } } });
            h.Link.Connect(h.Now);
            h.Advance(1 * Ms);
            Assert.IsFalse(h.Sent().Any(e => e.Type == "survey_answer"));
            h.Welcome();
            Assert.AreEqual(1, h.Sent().Count(e => e.Type == "survey_answer"));
        }

        [Test]
        public void HelloIsRetriedWithBackoff()
        {
            var h = new Harness(new HeadsetLinkOptions { HelloTimeoutNs = 100 * Ms, MaxRetryNs = 300 * Ms });
            var gaps = new List<long>();
            long last = h.Now;
            h.Link.Connect(h.Now);
            h.Sent();
            for (int i = 0; i < 1000 && gaps.Count < 4; i++)
            {
                h.Advance(1 * Ms);
                if (h.Sent().Any(e => e.Type == "hello"))
                {
                    gaps.Add((h.Now - last) / Ms);
                    last = h.Now;
                }
            }
            CollectionAssert.AreEqual(new long[] { 101, 201, 301, 301 }, gaps);
            Assert.AreEqual(5, h.Link.ConnectAttempts);
        }

        [Test]
        public void AHelloTheSocketRefusedGoesAgainSoon()
        {
            var h = new Harness();
            h.Link.Connect(h.Now);
            h.Sent();
            h.Link.OnSendFailed(h.Now);
            h.Advance(40 * Ms);
            Assert.IsEmpty(h.Sent());
            h.Advance(20 * Ms);
            Assert.AreEqual("hello", h.Sent().Single().Type);
            h.Link.OnSendFailed(h.Now);
            h.Advance(100 * Ms);
            Assert.IsEmpty(h.Sent(), "a second failure waits the normal interval");
            h.Advance(1000 * Ms);
            Assert.AreEqual("hello", h.Sent().Single().Type);
        }

        [Test]
        public void RefusalIsReportedAndRetriedSlowly()
        {
            var h = new Harness(new HeadsetLinkOptions { RefusedRetryNs = 500 * Ms });
            h.Link.Connect(h.Now);
            h.Welcome(null, false, "no common version");
            Assert.AreEqual(LinkState.Refused, h.Link.State);
            StringAssert.Contains("no common version", h.Events().Single(e => e.Kind == LinkEventKind.Refused).Detail);
            h.Sent();
            h.Advance(400 * Ms);
            Assert.IsEmpty(h.Sent());
            h.Advance(101 * Ms);
            Assert.AreEqual("hello", h.Sent().Single().Type);
        }

        [Test]
        public void AWelcomeForAVersionWeNeverOfferedIsARefusal()
        {
            var h = new Harness();
            h.Link.Connect(h.Now);
            h.Welcome(2);
            Assert.AreEqual(LinkState.Refused, h.Link.State);
            StringAssert.Contains("version 2", h.Events().Single().Detail);
        }

        [Test]
        public void StalledMainThreadShowsInTheHeartbeat()
        {
            var h = new Harness();
            h.Link.Connect(h.Now);
            h.Welcome();
            h.Link.MainThreadBeat(h.Now);
            var statuses = new List<string>();
            for (int i = 0; i < 20; i++)
            {
                h.Advance(100 * Ms);
                foreach (var e in h.Sent().Where(e => e.Type == "heartbeat"))
                {
                    statuses.Add(e.PayloadAs<HeartbeatMsg>().Status);
                    h.Reply("ack", new AckMsg { AckSeq = e.Seq, AckType = "heartbeat", Ok = true, Reason = "" });
                }
            }
            Assert.AreEqual("ok", statuses.First());
            Assert.AreEqual("main_thread_stalled", statuses.Last());
        }

        [Test]
        public void SubmitValidatesOnTheCallersThread()
        {
            var h = new Harness();
            var exc = Assert.Throws<ProtocolException>(() => h.Link.Submit("tlx_answer", Tlx(33)));
            Assert.AreEqual(RejectReasons.InvalidPayload, exc.Reason);
            Assert.Throws<ArgumentException>(() => h.Link.Submit("hello", new HelloMsg()));
            Assert.Throws<ArgumentException>(() => h.Link.Submit("cmo_pose", new CmoPoseMsg()));
            Assert.AreEqual(0, h.Link.PendingAnswers);
        }

        [Test]
        public void AlignmentResultAnswersTheAlignmentPoints()
        {
            var h = new Harness();
            h.Link.Connect(h.Now);
            h.Welcome();
            var points = new AlignmentCollector();
            points.Add(new Vec3d(0, 0, 0), new Vec3d(0, 0, 0));
            points.Add(new Vec3d(1, 0, 0), new Vec3d(0, 0, 1));
            points.Add(new Vec3d(0, 1, 0), new Vec3d(-1, 0, 0));
            long id = h.Link.Submit("alignment_points", points.Build());
            h.Advance(1 * Ms);
            Assert.AreEqual(1, h.Sent().Count(e => e.Type == "alignment_points"));
            h.Reply("alignment_result", new AlignmentResultMsg
            {
                Ok = true, Reason = "", Rotation = new QuaternionMsg { W = 1 }, Translation = new Vector3Msg(), RmsResidualM = 0, MaxResidualM = 0,
            });
            var ev = h.Events().Single(e => e.Kind == LinkEventKind.AlignmentResult);
            Assert.AreEqual(id, ev.AnswerId);
            Assert.IsTrue(ev.Ok);
        }

        [Test]
        public void StreamFramesAreCheckedForTopicAndLink()
        {
            var h = new Harness();
            var state = new SessionStateMsg { SessionId = "S-1", ParticipantId = "P-7K3Q", State = "task_go", SetIndex = 0, NSets = 16, TaskIndex = 0, NTasks = 8, Paused = false };
            h.Link.OnStreamFrame("session_state", h.Server.Encode("session_state", state), h.Now);
            h.Link.OnStreamFrame("ui_prompt", h.Server.Encode("session_state", state), h.Now);
            h.Link.OnStreamFrame("ack", h.Server.Encode("ack", new AckMsg { AckSeq = 0, AckType = "x", Ok = true, Reason = "" }), h.Now);
            Assert.AreEqual(1, h.Link.Stream.Drain().Count);
            Assert.AreEqual(1, h.Link.StreamInbox.RejectedCount(RejectReasons.Malformed), "topic frame does not match the type");
            Assert.AreEqual(1, h.Link.StreamInbox.RejectedCount(RejectReasons.UnknownType), "ack does not travel on the stream");
            Assert.AreEqual(1, h.Events().Count(e => e.Kind == LinkEventKind.Rejected), "reject events are rate-limited");
        }

        [Test]
        public void GoodbyeIsSentOnlyWhenConnected()
        {
            var h = new Harness();
            Assert.IsFalse(h.Link.Goodbye("application quit"));
            Assert.IsEmpty(h.Sent());
            h.Link.Connect(h.Now);
            h.Welcome();
            h.Sent();
            Assert.IsTrue(h.Link.Goodbye("application quit"));
            var bye = h.Sent().Single();
            Assert.AreEqual("goodbye", bye.Type);
            Assert.AreEqual(LinkState.Idle, h.Link.State);
            Assert.IsFalse(h.Link.GoodbyeAcked);
            h.Reply("ack", new AckMsg { AckSeq = bye.Seq, AckType = "goodbye", Ok = true, Reason = "" });
            Assert.IsTrue(h.Link.GoodbyeAcked);
        }
    }
}
