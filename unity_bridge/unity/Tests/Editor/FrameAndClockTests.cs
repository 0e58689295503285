using System;
using System.Collections.Generic;
using System.Linq;
using Comanip.Headset.Protocol;
using Newtonsoft.Json.Linq;
using NUnit.Framework;

namespace Comanip.Headset.Tests
{
    [TestFixture]
    public class FrameTests
    {
        private const double Tol = 1e-9;

        private static Vec3d V(JToken a)
        {
            return new Vec3d((double)a[0], (double)a[1], (double)a[2]);
        }

        private static Quatd Q(JToken a)
        {
            return new Quatd((double)a[0], (double)a[1], (double)a[2], (double)a[3]);
        }

        private static void Near(Vec3d expected, Vec3d actual, string what)
        {
            Assert.That(actual.X, Is.EqualTo(expected.X).Within(Tol), what + " x");
            Assert.That(actual.Y, Is.EqualTo(expected.Y).Within(Tol), what + " y");
            Assert.That(actual.Z, Is.EqualTo(expected.Z).Within(Tol), what + " z");
        }

        private static void Near(Quatd expected, Quatd actual, string what)
        {
            Assert.That(actual.X, Is.EqualTo(expected.X).Within(Tol), what + " qx");
            Assert.That(actual.Y, Is.EqualTo(expected.Y).Within(Tol), what + " qy");
            Assert.That(actual.Z, Is.EqualTo(expected.Z).Within(Tol), what + " qz");
            Assert.That(actual.W, Is.EqualTo(expected.W).Within(Tol), what + " qw");
        }

        private static IEnumerable<JObject> Cases()
        {
            var cases = ((JArray)VectorFiles.Load("frames.json")["cases"]).Cast<JObject>().ToList();
            Assert.Greater(cases.Count, 5);
            return cases;
        }

        [Test]
        public void VectorsConvertToUnityAsInPython()
        {
            foreach (JObject c in Cases())
            {
                string name = c["protocol"].ToString(Newtonsoft.Json.Formatting.None);
                Near(V(c["unity"]["position"]), ProtocolFrames.PositionToUnity(V(c["protocol"]["position"])), name);
                Near(Q(c["unity"]["quaternion"]), ProtocolFrames.QuaternionToUnity(Q(c["protocol"]["quaternion"])), name);
            }
        }

        [Test]
        public void ConversionsInvertEachOther()
        {
            foreach (JObject c in Cases())
            {
                Vec3d p = V(c["protocol"]["position"]);
                Quatd q = Q(c["protocol"]["quaternion"]);
                Near(p, ProtocolFrames.PositionFromUnity(ProtocolFrames.PositionToUnity(p)), "position round trip");
                Near(q, ProtocolFrames.QuaternionFromUnity(ProtocolFrames.QuaternionToUnity(q)), "quaternion round trip");
            }
        }

        [Test]
        public void RotatingThenMappingEqualsMappingThenRotating()
        {
            // The property that makes the quaternion map right: a rotated point lands in the same
            // place whichever frame it is rotated in.
            var points = new[] { new Vec3d(1, 0, 0), new Vec3d(0, 1, 0), new Vec3d(0, 0, 1), new Vec3d(0.3, -0.7, 1.9) };
            foreach (JObject c in Cases())
            {
                Quatd q = Q(c["protocol"]["quaternion"]);
                Quatd qu = ProtocolFrames.QuaternionToUnity(q);
                foreach (var p in points)
                    Near(ProtocolFrames.PositionToUnity(q.Rotate(p)), qu.Rotate(ProtocolFrames.PositionToUnity(p)), "rotation " + q);
            }
        }

        [Test]
        public void ForwardLeftUpLandOnUnityAxes()
        {
            Near(new Vec3d(0, 0, 1), ProtocolFrames.PositionToUnity(new Vec3d(1, 0, 0)), "forward -> +z");
            Near(new Vec3d(-1, 0, 0), ProtocolFrames.PositionToUnity(new Vec3d(0, 1, 0)), "left -> -x");
            Near(new Vec3d(0, 1, 0), ProtocolFrames.PositionToUnity(new Vec3d(0, 0, 1)), "up -> +y");
        }

        [Test]
        public void PoseMessagesAreNormalisedAndConverted()
        {
            var msg = new PoseInFrameMsg
            {
                Timestamp = new TimeMsg(), FrameId = "world",
                Pose = new PoseMsg { Position = new Vector3Msg { X = 1, Y = 2, Z = 3 }, Orientation = new QuaternionMsg { X = 0, Y = 0, Z = 0, W = 2 } },
            };
            Pose3d u = ProtocolFrames.ToUnity(msg);
            Near(new Vec3d(-2, 3, 1), u.Position, "position");
            Near(Quatd.Identity, u.Orientation, "orientation normalised");
            msg.Pose.Orientation.W = 0;
            Near(Quatd.Identity, ProtocolFrames.ToUnity(msg).Orientation, "zero quaternion falls back to identity");
        }
    }

    [TestFixture]
    public class ClockTests
    {
        [Test]
        public void SamplesMatchThePythonVectors()
        {
            JObject v = VectorFiles.Load("clock.json");
            var samples = new List<ClockSample>();
            foreach (JObject row in (JArray)v["samples"])
            {
                ClockSample s = ClockMath.Sample((long)row["t1_ns"], (long)row["t2_ns"], (long)row["t3_ns"], (long)row["t4_ns"]);
                Assert.AreEqual((long)row["offset_ns"], s.OffsetNs);
                Assert.AreEqual((long)row["delay_ns"], s.DelayNs);
                samples.Add(s);
            }
            ClockEstimate best = ClockMath.Best(samples);
            Assert.AreEqual((long)v["burst_best"]["offset_ns"], best.OffsetNs);
            Assert.AreEqual((long)v["burst_best"]["delay_ns"], best.DelayNs);
            Assert.AreEqual((int)v["burst_best"]["samples"], best.Samples);
        }

        [Test]
        public void OddNegativeOffsetsRoundDownLikePython()
        {
            // Python: ((0 - 10) + (0 - 1)) // 2 == -6
            Assert.AreEqual(-6, ClockMath.Sample(10, 0, 0, 1).OffsetNs);
            Assert.AreEqual(5, ClockMath.Sample(0, 6, 6, 1).OffsetNs);
        }

        [Test]
        public void BurstIgnoresStaleAndDuplicatePongsAndExpiresLostOnes()
        {
            var burst = new ClockBurst(3);
            burst.PingSent(0, 100);
            burst.PingSent(1, 200);
            burst.PingSent(2, 300);
            Assert.IsTrue(burst.PongReceived(0, 100, 1150, 1160, 220));
            Assert.IsFalse(burst.PongReceived(0, 100, 1150, 1160, 220), "duplicate");
            Assert.IsFalse(burst.PongReceived(1, 999, 1, 1, 1), "t1 does not match the ping");
            Assert.IsTrue(burst.PongReceived(1, 200, 1210, 1215, 240));
            Assert.IsFalse(burst.Done, "ping 2 is still out");
            burst.Expire(5000, 1000);
            Assert.IsTrue(burst.Done);
            ClockEstimate est = burst.Estimate().Value;
            Assert.AreEqual(2, est.Samples);
            Assert.AreEqual(35, est.DelayNs, "the second sample has the smaller delay");
        }

        [Test]
        public void MonotonicClockNeverGoesBack()
        {
            long a = MonotonicClock.NowNs();
            long b = MonotonicClock.NowNs();
            Assert.Greater(a, 0);
            Assert.GreaterOrEqual(b, a);
        }
    }
}
