using System.Collections.Generic;
using Comanip.Headset.Protocol;
using NUnit.Framework;

namespace Comanip.Headset.Tests
{
    [TestFixture]
    public class HeadsetViewTests
    {
        private const long S = 1000000000L;
        private readonly MessageEncoder _server = new MessageEncoder(() => 1);

        private Envelope Msg(string type, object payload)
        {
            return Codec.Decode(_server.Encode(type, payload));
        }

        private static UiPromptMsg Prompt(string kind, double? timer = null, double? countdown = null)
        {
            return new UiPromptMsg { Kind = kind, Text = kind, TimerS = timer, CountdownS = countdown };
        }

        private static PoseInFrameMsg Pose(double x, double y, double z)
        {
            return new PoseInFrameMsg
            {
                Timestamp = new TimeMsg(), FrameId = "world",
                Pose = new PoseMsg { Position = new Vector3Msg { X = x, Y = y, Z = z }, Orientation = new QuaternionMsg { W = 1 } },
            };
        }

        [Test]
        public void GoStartsTheTaskTimerAndPauseStopsIt()
        {
            var view = new HeadsetView();
            var log = new List<string>();
            var times = new List<double>();
            view.Go += (text, t) => log.Add("go " + t);
            view.PauseCountdown += (text, left) => log.Add("pause " + left);
            view.TaskTime += times.Add;
            view.Dispatch(Msg("ui_prompt", Prompt("go", 0.0)), 10 * S);
            view.Tick(10 * S + S / 2);
            view.Dispatch(Msg("ui_prompt", Prompt("timer", 2.0)), 12 * S);
            view.Tick(12 * S + S / 4);
            view.Dispatch(Msg("ui_prompt", Prompt("pause", null, 5.0)), 13 * S);
            view.Tick(14 * S);
            CollectionAssert.AreEqual(new[] { "go 0", "pause 5" }, log);
            Assert.AreEqual(2, times.Count, "no timer events once paused");
            Assert.That(times[0], Is.EqualTo(0.5).Within(1e-9));
            Assert.That(times[1], Is.EqualTo(2.25).Within(1e-9), "the server's value wins, the local clock fills in");
            Assert.That(view.TaskElapsed(20 * S), Is.EqualTo(3.0).Within(1e-9), "frozen at the pause");
        }

        [Test]
        public void AMessageSentAgainUnchangedIsAppliedOnce()
        {
            var view = new HeadsetView();
            var log = new List<string>();
            view.Go += (text, t) => log.Add("go " + t);
            view.PauseCountdown += (text, left) => log.Add("pause " + left);
            var go = Msg("ui_prompt", Prompt("go", 0.0));
            view.Dispatch(go, 10 * S);
            view.Dispatch(go, 13 * S);  // the stream's refresh (or a replay) of the current prompt
            Assert.That(view.TaskElapsed(13 * S), Is.EqualTo(3.0).Within(1e-9), "the timer was not set back");
            var pause = Msg("ui_prompt", Prompt("pause", null, 5.0));
            view.Dispatch(pause, 14 * S);
            view.Dispatch(pause, 15 * S);  // the stream's refresh of the current prompt: same seq and stamp
            CollectionAssert.AreEqual(new[] { "go 0", "pause 5" }, log);
            var restarted = new MessageEncoder(() => 2);  // a restarted server: seqs start again, new stamps
            view.Dispatch(Codec.Decode(restarted.Encode("ui_prompt", Prompt("pause", null, 5.0))), 16 * S);
            CollectionAssert.AreEqual(new[] { "go 0", "pause 5", "pause 5" }, log, "a new message is applied");
        }

        [Test]
        public void GoalIsShownConvertedOrHidden()
        {
            var view = new HeadsetView();
            var shown = new List<bool>();
            Pose3d last = default(Pose3d);
            view.GoalCmo += (visible, pose, goal) => { shown.Add(visible); last = pose; };
            view.Dispatch(Msg("task_goal", new TaskGoalMsg { Goal = Pose(1, -1, 0), Task = "t_xy+-", SetIndex = 0, TaskIndex = 3, Attempt = 1 }), 0);
            Assert.AreEqual(1.0, last.Position.X, 1e-12, "protocol y=-1 (right) is Unity x=+1");
            Assert.AreEqual(1.0, last.Position.Z, 1e-12, "protocol x=1 (forward) is Unity z=+1");
            view.Dispatch(Msg("task_goal", new TaskGoalMsg { Goal = null, Task = null, SetIndex = null, TaskIndex = null, Attempt = 0 }), 0);
            CollectionAssert.AreEqual(new[] { true, false }, shown);
        }

        [Test]
        public void LiveCmoPoseIsInUnityFrame()
        {
            var view = new HeadsetView();
            Pose3d got = default(Pose3d);
            view.LiveCmoPose += p => got = p;
            var msg = new CmoPoseMsg { Timestamp = new TimeMsg(), FrameId = "world", Pose = Pose(0.25, 0.02, 0.9).Pose };
            view.Dispatch(Msg("cmo_pose", msg), 0);
            Assert.AreEqual(-0.02, got.Position.X, 1e-12);
            Assert.AreEqual(0.9, got.Position.Y, 1e-12);
            Assert.AreEqual(0.25, got.Position.Z, 1e-12);
        }

        [Test]
        public void OperatorPauseIsRaisedOnChangeOnly()
        {
            var view = new HeadsetView();
            var changes = new List<bool>();
            int states = 0;
            view.PausedChanged += changes.Add;
            view.SessionState += s => states++;
            foreach (bool paused in new[] { false, false, true, true, false })
                view.Dispatch(Msg("session_state", new SessionStateMsg { SessionId = "S", ParticipantId = "P-1", State = "task_go", SetIndex = 0, NSets = 16, TaskIndex = 0, NTasks = 8, Paused = paused }), 0);
            CollectionAssert.AreEqual(new[] { false, true, false }, changes);
            Assert.AreEqual(5, states);
        }

        [Test]
        public void PromptsReachTheirEvents()
        {
            var view = new HeadsetView();
            var log = new List<string>();
            view.Instruction += t => log.Add("instruction");
            view.PromptCleared += () => log.Add("clear");
            view.TlxPrompt += p => log.Add("tlx " + p.Subscales.Count);
            view.SurveyPrompt += p => log.Add("survey " + p.Items[0].Scale);
            view.Dispatch(Msg("ui_prompt", Prompt("instruction")), 0);
            view.Dispatch(Msg("ui_prompt", Prompt("clear")), 0);
            var sub = new List<TlxPromptMsg.SubscalesItem>();
            foreach (var id in new[] { "mental", "physical", "temporal", "performance", "effort", "frustration" })
                sub.Add(new TlxPromptMsg.SubscalesItem { Id = id, Label = id, Question = "?", AnchorLow = "Low", AnchorHigh = "High" });
            view.Dispatch(Msg("tlx_prompt", new TlxPromptMsg { PromptId = "tlx-0", SetIndex = 0, Subscales = sub, Weighted = false, Pairs = new List<List<string>>() }), 0);
            view.Dispatch(Msg("survey_prompt", new SurveyPromptMsg
            {
                PromptId = "pre", Questionnaire = "pre_study",
                Items = new List<SurveyPromptMsg.ItemsItem> { new SurveyPromptMsg.ItemsItem { Id = "safe", Text = "?", Scale = "likert_5", AnchorLow = "Not at all", AnchorHigh = "Very" } },
            }), 0);
            CollectionAssert.AreEqual(new[] { "instruction", "clear", "tlx 6", "survey likert_5" }, log);
        }
    }

    [TestFixture]
    public class AlignmentCollectorTests
    {
        [Test]
        public void CmoCornerIsTransformedByTheTrackedPose()
        {
            // CMO at (1, 2, 0.9), yawed +90 deg: its +x corner offset points along world +y.
            double h = System.Math.Sqrt(0.5);
            var pose = new PoseInFrameMsg
            {
                Timestamp = new TimeMsg(), FrameId = "world",
                Pose = new PoseMsg { Position = new Vector3Msg { X = 1, Y = 2, Z = 0.9 }, Orientation = new QuaternionMsg { X = 0, Y = 0, Z = h, W = h } },
            };
            var c = new AlignmentCollector();
            Vec3d corner = AlignmentCollector.CmoCorners(1.37, 0.55)[0];
            c.AddCmoPoint(pose, corner, new Vec3d(-0.5, 1.0, 2.0));
            c.Add(new Vec3d(0, 0, 0), new Vec3d(0, 0, 0));
            Assert.Throws<System.InvalidOperationException>(() => c.Build());
            c.Add(new Vec3d(1, 0, 0), new Vec3d(0, 0, 1));
            var msg = c.Build();
            Assert.AreEqual(1 - 0.275, msg.Pairs[0].Tracking.X, 1e-9);
            Assert.AreEqual(2 + 0.685, msg.Pairs[0].Tracking.Y, 1e-9);
            Assert.AreEqual(0.9, msg.Pairs[0].Tracking.Z, 1e-9);
            Assert.AreEqual(2.0, msg.Pairs[0].Headset.X, 1e-12, "Unity z (forward) is protocol x");
            Assert.AreEqual(0.5, msg.Pairs[0].Headset.Y, 1e-12, "Unity -x (left) is protocol y");
            Assert.AreEqual(1.0, msg.Pairs[0].Headset.Z, 1e-12, "Unity y (up) is protocol z");
            Codec.CheckPayload("alignment_points", Codec.ToPayload(msg));
        }

        [Test]
        public void TrackingRootPoseMapsTrackingPointsOntoHeadsetPointsInUnity()
        {
            // A fit headset <- tracking: rotate 90 deg about z, then translate (1, 2, 0).
            double h = System.Math.Sqrt(0.5);
            var fit = new AlignmentResultMsg
            {
                Ok = true, Reason = "", Rotation = new QuaternionMsg { Z = h, W = h }, Translation = new Vector3Msg { X = 1, Y = 2, Z = 0 },
                RmsResidualM = 0.001, MaxResidualM = 0.002,
            };
            Pose3d root = AlignmentCollector.TrackingRootPose(fit);
            var p = new Vec3d(0.4, -0.3, 0.9);
            Vec3d headsetProtocol = new Pose3d(new Vec3d(1, 2, 0), new Quatd(0, 0, h, h)).TransformPoint(p);
            Vec3d viaUnity = root.TransformPoint(ProtocolFrames.PositionToUnity(p));
            Vec3d expected = ProtocolFrames.PositionToUnity(headsetProtocol);
            Assert.AreEqual(expected.X, viaUnity.X, 1e-9);
            Assert.AreEqual(expected.Y, viaUnity.Y, 1e-9);
            Assert.AreEqual(expected.Z, viaUnity.Z, 1e-9);
            fit.Ok = false;
            Assert.Throws<System.InvalidOperationException>(() => AlignmentCollector.TrackingRootPose(fit));
        }
    }
}
