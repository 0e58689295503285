using System;
using System.Collections.Generic;
using System.Linq;
using System.Text;
using Comanip.Headset.Protocol;
using Newtonsoft.Json.Linq;
using NUnit.Framework;

namespace Comanip.Headset.Tests
{
    /// <summary>Every vector in messages.json classifies exactly as protocols/codec.py classifies it.</summary>
    [TestFixture]
    public class MessageVectorTests
    {
        private static byte[] Utf8(string s)
        {
            return Encoding.UTF8.GetBytes(s);
        }

        [Test]
        public void ConstantsMatchThePythonCodec()
        {
            JObject v = VectorFiles.Load("messages.json");
            Assert.AreEqual((int)v["protocol_version"], ProtocolConstants.ProtocolVersion);
            Assert.AreEqual((int)v["max_message_bytes"], ProtocolConstants.MaxMessageBytes);
        }

        [Test]
        public void EveryValidVectorDecodes()
        {
            var valid = (JArray)VectorFiles.Load("messages.json")["valid"];
            Assert.Greater(valid.Count, 20);
            var failures = new List<string>();
            foreach (JObject vec in valid)
            {
                try
                {
                    Envelope env = Codec.Decode(Utf8((string)vec["wire"]));
                    if (env.Type != (string)vec["type"])
                        failures.Add(vec["type"] + ": decoded as " + env.Type);
                }
                catch (ProtocolException exc)
                {
                    failures.Add(vec["type"] + ": rejected (" + exc.Reason + ") " + exc.Message);
                }
            }
            Assert.IsEmpty(failures, string.Join("\n", failures.ToArray()));
        }

        [Test]
        public void EveryMessageTypeHasAValidVector()
        {
            var types = ((JArray)VectorFiles.Load("messages.json")["valid"]).Select(v => (string)v["type"]).Distinct().ToList();
            var missing = Codec.MessageTypes.Where(t => !types.Contains(t)).ToList();
            Assert.IsEmpty(missing, "types without a vector: " + string.Join(", ", missing.ToArray()));
            CollectionAssert.AreEquivalent(Codec.MessageTypes.ToList(), MessageClasses.ByType.Keys.ToList());
        }

        [Test]
        public void EveryInvalidVectorIsRejectedWithThePythonReason()
        {
            var invalid = (JArray)VectorFiles.Load("messages.json")["invalid"];
            Assert.Greater(invalid.Count, 5);
            var failures = new List<string>();
            foreach (JObject vec in invalid)
            {
                string expected = (string)vec["reason"];
                try
                {
                    Codec.Decode(Utf8((string)vec["wire"]));
                    failures.Add(vec["name"] + ": accepted, expected " + expected);
                }
                catch (ProtocolException exc)
                {
                    if (exc.Reason != expected)
                        failures.Add(vec["name"] + ": " + exc.Reason + " (" + exc.Message + "), expected " + expected);
                }
            }
            Assert.IsEmpty(failures, string.Join("\n", failures.ToArray()));
        }

        [Test]
        public void TypedPayloadsRoundTripThroughTheirMessageClasses()
        {
            var failures = new List<string>();
            foreach (JObject vec in (JArray)VectorFiles.Load("messages.json")["valid"])
            {
                Envelope env = Codec.Decode(Utf8((string)vec["wire"]));
                Type cls = MessageClasses.ByType[env.Type];
                object typed = env.Payload.ToObject(cls, Codec.Serializer);
                JObject back = Codec.ToPayload(typed);
                if (!JToken.DeepEquals(Normalise(back), Normalise(env.Payload)))
                    failures.Add(env.Type + ":\n  wire " + env.Payload.ToString(Newtonsoft.Json.Formatting.None)
                                 + "\n  back " + back.ToString(Newtonsoft.Json.Formatting.None));
                try
                {
                    Codec.CheckPayload(env.Type, back);
                }
                catch (ProtocolException exc)
                {
                    failures.Add(env.Type + ": re-encoded payload invalid: " + exc.Message);
                }
            }
            Assert.IsEmpty(failures, string.Join("\n", failures.ToArray()));
        }

        /// <summary>Numbers as doubles, so 0 and 0.0 compare equal (JSON does not tell them apart either).</summary>
        private static JToken Normalise(JToken t)
        {
            var copy = t.DeepClone();
            foreach (var v in ((JContainer)copy).Descendants().OfType<JValue>().Where(x => x.Type == JTokenType.Integer).ToList())
                v.Replace(new JValue((double)v));
            return copy;
        }

        [Test]
        public void EncoderStampsAndCountsAndRejectsBadPayloads()
        {
            long now = 42;
            var enc = new MessageEncoder(() => now);
            byte[] first = enc.Encode("heartbeat", new HeartbeatMsg { ClientId = "headset-1", Status = "ok" });
            now = 43;
            Envelope second = Codec.Decode(enc.Encode("heartbeat", new HeartbeatMsg { ClientId = "headset-1", Status = "ok" }));
            Assert.AreEqual(0, Codec.Decode(first).Seq);
            Assert.AreEqual(1, second.Seq);
            Assert.AreEqual(43, second.StampNs);
            var bad = Assert.Throws<ProtocolException>(() => enc.Encode("heartbeat", new HeartbeatMsg { ClientId = "Jane Doe", Status = "ok" }));
            Assert.AreEqual(RejectReasons.InvalidPayload, bad.Reason);
            StringAssert.Contains("payload.client_id", bad.Message);
            var nan = Assert.Throws<ProtocolException>(() => enc.Encode("cmo_pose", Pose(double.NaN)));
            Assert.AreEqual(RejectReasons.InvalidPayload, nan.Reason);
            Assert.AreEqual(2, enc.NextSeq, "a refused message takes no seq");
        }

        private static CmoPoseMsg Pose(double x)
        {
            return new CmoPoseMsg
            {
                Timestamp = new TimeMsg { Sec = 1, Nsec = 0 },
                FrameId = "world",
                Pose = new PoseMsg
                {
                    Position = new Vector3Msg { X = x, Y = 0, Z = 0 },
                    Orientation = new QuaternionMsg { X = 0, Y = 0, Z = 0, W = 1 },
                },
            };
        }

        [Test]
        public void EncodedFramesAreWhatPythonExpects()
        {
            var enc = new MessageEncoder(() => 7);
            string text = Encoding.UTF8.GetString(enc.Encode("ui_prompt", new UiPromptMsg { Kind = "pause", Text = "Next task in", TimerS = null, CountdownS = 3.0 }));
            JObject obj = JObject.Parse(text);
            CollectionAssert.AreEqual(new[] { "type", "version", "seq", "stamp_ns", "payload" }, obj.Properties().Select(p => p.Name).ToArray());
            Assert.AreEqual(JTokenType.Null, obj["payload"]["timer_s"].Type, "nullable fields are sent as null, as the schema requires");
            Assert.IsFalse(text.Contains("\n"));
        }

        [Test]
        public void InboxCountsRejectsByReasonAndFiltersByLink()
        {
            var inbox = new Inbox(ProtocolConstants.RequestLink, HeadsetLink.InboundTypes(ProtocolConstants.RequestLink));
            var enc = new MessageEncoder(() => 1);
            Assert.IsNotNull(inbox.Accept(enc.Encode("ack", new AckMsg { AckSeq = 1, AckType = "heartbeat", Ok = true, Reason = "" }), 5));
            Assert.IsNull(inbox.Accept(enc.Encode("cmo_pose", Pose(1)), 5));
            Assert.AreEqual(RejectReasons.UnknownType, inbox.LastRejectReason);
            Assert.IsNull(inbox.Accept(Utf8("{"), 5));
            Assert.AreEqual(1, inbox.RejectedCount(RejectReasons.Malformed));
            Assert.AreEqual(2, inbox.RejectedTotal);
            Assert.AreEqual(1, inbox.Accepted);
        }

        [Test]
        public void LinkTypeSetsComeFromTheSchemas()
        {
            CollectionAssert.AreEquivalent(new[] { "ack", "alignment_result", "clock_ping", "clock_pong", "welcome" },
                HeadsetLink.InboundTypes(ProtocolConstants.RequestLink));
            CollectionAssert.AreEquivalent(new[] { "clock_offset", "cmo_pose", "session_state", "survey_prompt", "task_goal", "tlx_prompt", "ui_prompt" },
                HeadsetLink.InboundTypes(ProtocolConstants.StreamLink));
        }
    }
}
