using System;
using System.Collections.Generic;
using System.Linq;
using System.Threading;
using Comanip.Headset.Protocol;
using NUnit.Framework;

namespace Comanip.Headset.Tests
{
    [TestFixture]
    public class MailboxTests
    {
        private static TopicMailbox<string> Box(int bound = 64)
        {
            return new TopicMailbox<string>(new Dictionary<string, TopicPolicy> { { "ui_prompt", TopicPolicy.Queue } }, bound);
        }

        [Test]
        public void LatestTopicsKeepOnlyTheNewest()
        {
            var box = Box();
            for (int i = 0; i < 100; i++)
                box.Put("cmo_pose", "pose " + i);
            box.Put("task_goal", "goal");
            CollectionAssert.AreEqual(new[] { "pose 99", "goal" }, box.Drain());
            Assert.AreEqual(99, box.Superseded("cmo_pose"));
            Assert.IsEmpty(box.Drain());
        }

        [Test]
        public void QueueTopicsKeepEveryMessageInOrder()
        {
            var box = Box();
            box.Put("ui_prompt", "go");
            box.Put("cmo_pose", "pose 1");
            box.Put("ui_prompt", "timer");
            box.Put("cmo_pose", "pose 2");
            CollectionAssert.AreEqual(new[] { "go", "timer", "pose 2" }, box.Drain());
        }

        [Test]
        public void QueueTopicsDropTheOldestOverTheBound()
        {
            var box = Box(2);
            box.Put("ui_prompt", "a");
            box.Put("ui_prompt", "b");
            box.Put("ui_prompt", "c");
            CollectionAssert.AreEqual(new[] { "b", "c" }, box.Drain());
            Assert.AreEqual(1, box.Superseded("ui_prompt"));
        }

        [Test]
        public void AProducerThreadAndAConsumerLoseNothingQueuedAndEndOnTheNewest()
        {
            var box = Box(100000);
            const int n = 20000;
            var producer = new Thread(() =>
            {
                for (int i = 0; i < n; i++)
                {
                    box.Put("ui_prompt", "p" + i);
                    box.Put("cmo_pose", "x" + i);
                }
            });
            var prompts = new List<string>();
            string lastPose = null;
            Action drain = () =>
            {
                foreach (var item in box.Drain())
                    if (item.StartsWith("p", StringComparison.Ordinal))
                        prompts.Add(item);
                    else
                        lastPose = item;
            };
            producer.Start();
            while (producer.IsAlive)
                drain();
            producer.Join();
            drain();
            Assert.AreEqual(n, prompts.Count);
            CollectionAssert.AreEqual(Enumerable.Range(0, n).Select(i => "p" + i).ToList(), prompts);
            Assert.AreEqual("x" + (n - 1), lastPose);
        }
    }

    [TestFixture]
    public class NegotiationTests
    {
        [Test]
        public void HighestCommonVersion()
        {
            var ours = new List<int> { 1, 2, 3 };
            Assert.AreEqual(3, VersionNegotiation.Negotiate(1, 5, ours));
            Assert.AreEqual(2, VersionNegotiation.Negotiate(1, 2, ours));
            Assert.IsNull(VersionNegotiation.Negotiate(4, 9, ours));
            Assert.AreEqual(1, VersionNegotiation.Negotiate(1, 1));
        }

        private static WelcomeMsg Welcome(bool accepted, long? version, string reason = "")
        {
            return new WelcomeMsg { Accepted = accepted, Version = version, Reason = reason, ServerId = "experiment-server", SessionId = null, HeartbeatIntervalMs = 250 };
        }

        [Test]
        public void WelcomeChecks()
        {
            Assert.IsNull(VersionNegotiation.CheckWelcome(Welcome(true, 1)));
            StringAssert.Contains("version 2", VersionNegotiation.CheckWelcome(Welcome(true, 2)));
            StringAssert.Contains("no version", VersionNegotiation.CheckWelcome(Welcome(true, null)));
            StringAssert.Contains("no common version", VersionNegotiation.CheckWelcome(Welcome(false, null, "no common version")));
        }
    }

    [TestFixture]
    public class Z85Tests
    {
        [Test]
        public void Rfc32Example()
        {
            var bytes = new byte[] { 0x86, 0x4F, 0xD2, 0x6F, 0xB5, 0x59, 0xF7, 0x5B };
            Assert.AreEqual("HelloWorld", Z85.Encode(bytes));
            CollectionAssert.AreEqual(bytes, Z85.Decode("HelloWorld"));
        }

        [Test]
        public void KeyPrintedByPyzmqDecodesToItsBytes()
        {
            // public key from zmq.curve_keypair(); bytes from zmq.utils.z85.decode of the same text
            byte[] key = Z85.DecodeCurveKey("gS:jXs6YHaJDLQ[U$X0&pvQ]3g7ex[5%gF>o[}5a", "server key");
            CollectionAssert.AreEqual(new byte[] { 51, 201, 101, 216, 87, 93, 104, 151, 141, 118, 9, 64, 177, 77, 78, 250,
                78, 241, 73, 121, 50, 11, 121, 235, 18, 144, 208, 214, 77, 134, 209, 100 }, key);
            Assert.AreEqual("gS:jXs6YHaJDLQ[U$X0&pvQ]3g7ex[5%gF>o[}5a", Z85.Encode(key));
        }

        [Test]
        public void BadKeysSayWhich()
        {
            var exc = Assert.Throws<FormatException>(() => Z85.DecodeCurveKey("short", "server key"));
            StringAssert.Contains("server key", exc.Message);
            Assert.Throws<FormatException>(() => Z85.Decode("Hello\"orld"));
        }
    }
}

namespace Comanip.Headset.Tests
{
    [TestFixture]
    public class TransportSettingsTests
    {
        private const string Key = "gS:jXs6YHaJDLQ[U$X0&pvQ]3g7ex[5%gF>o[}5a";

        [Test]
        public void LoopbackNeedsNoKeys()
        {
            Assert.IsNull(CurveKeys.Decide("127.0.0.1", "", "", ""));
            Assert.IsNull(CurveKeys.Decide("localhost", null, null, null));
            Assert.IsTrue(TransportSettings.IsLoopback("127.1.2.3"));
            Assert.IsFalse(TransportSettings.IsLoopback("10.0.0.5"));
        }

        [Test]
        public void OffLoopbackWithoutKeysIsAnErrorThatSaysWhatToSet()
        {
            var exc = Assert.Throws<ArgumentException>(() => CurveKeys.Decide("10.0.0.5", "", "", ""));
            StringAssert.Contains("CURVE", exc.Message);
        }

        [Test]
        public void KeysAreDecodedAndABadOneIsNamed()
        {
            CurveKeys keys = CurveKeys.Decide("10.0.0.5", Key, Key, Key);
            Assert.AreEqual(32, keys.ServerPublic.Length);
            var exc = Assert.Throws<FormatException>(() => CurveKeys.Decide("127.0.0.1", Key, "nope", Key));
            StringAssert.Contains("headset secret key", exc.Message);
        }

        [Test]
        public void Urls()
        {
            Assert.AreEqual("tcp://127.0.0.1:5560", TransportSettings.Url("127.0.0.1", 5560));
            Assert.AreEqual("tcp://[::1]:5561", TransportSettings.Url("::1", 5561));
        }
    }
}
