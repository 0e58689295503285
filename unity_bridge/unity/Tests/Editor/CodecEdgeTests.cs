using System.Text;
using Comanip.Headset.Protocol;
using Newtonsoft.Json.Linq;
using NUnit.Framework;

namespace Comanip.Headset.Tests
{
    /// <summary>Where Newtonsoft is more lenient than Python's json/fastjsonschema, the codec follows Python.</summary>
    [TestFixture]
    public class CodecEdgeTests
    {
        private const string Ack = "{\"type\":\"ack\",\"version\":1,\"seq\":0,\"stamp_ns\":5,\"payload\":{\"ack_seq\":1,\"ack_type\":\"heartbeat\",\"ok\":true,\"reason\":\"\"}}";

        private static string Reason(string wire)
        {
            try
            {
                Codec.Decode(Encoding.UTF8.GetBytes(wire));
                return "accepted";
            }
            catch (ProtocolException exc)
            {
                return exc.Reason;
            }
        }

        [Test]
        public void TheReferenceFrameIsAccepted()
        {
            Assert.AreEqual("accepted", Reason(Ack));
        }

        [Test]
        public void JsonThatPythonRefusesIsMalformed()
        {
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"type\"", "'type'")), "single-quoted name");
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"heartbeat\"", "'heartbeat'")), "single-quoted string");
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"type\":", "type:")), "bare name");
            Assert.AreEqual("malformed", Reason(Ack + "/* c */"), "comment after the document");
            Assert.AreEqual("malformed", Reason(Ack + " {}"), "second document");
            Assert.AreEqual("malformed", Reason(""), "empty");
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"stamp_ns\":5", "\"stamp_ns\":NaN")), "NaN");
        }

        [Test]
        public void InvalidUtf8IsMalformed()
        {
            byte[] data = Encoding.UTF8.GetBytes(Ack.Replace("heartbeat", "heartbea?"));
            data[System.Array.IndexOf(data, (byte)'?')] = 0xFF;
            try
            {
                Codec.Decode(data);
                Assert.Fail("accepted invalid UTF-8");
            }
            catch (ProtocolException exc)
            {
                Assert.AreEqual("malformed", exc.Reason);
            }
        }

        [Test]
        public void IntegralFloatsAreIntegersButBooleansAreNot()
        {
            Assert.AreEqual("accepted", Reason(Ack.Replace("\"seq\":0", "\"seq\":0.0")), "fastjsonschema accepts 0.0 as an integer");
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"seq\":0", "\"seq\":0.5")));
            Assert.AreEqual("invalid_payload", Reason(Ack.Replace("\"ack_seq\":1", "\"ack_seq\":true")));
            Assert.AreEqual("invalid_payload", Reason(Ack.Replace("\"ok\":true", "\"ok\":1")));
        }

        [Test]
        public void PatternsAnchorAtTheVeryEnd()
        {
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"type\":\"ack\"", "\"type\":\"ack\\n\"")), "$ must not match before a final newline");
        }

        [Test]
        public void VersionIsCheckedAfterTheEnvelopeAndBeforeTheType()
        {
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"version\":1", "\"version\":0")), "version < 1 breaks the envelope");
            Assert.AreEqual("wrong_version", Reason(Ack.Replace("\"version\":1", "\"version\":9").Replace("\"ack\"", "\"teleport\"")));
        }

        [Test]
        public void NumbersOutOfRangeGetPythonsReasonWhereverTheyAre()
        {
            Assert.AreEqual("non_finite", Reason(Ack.Replace("\"ack_seq\":1", "\"ack_seq\":1E+400")), "upper-case exponent");
            Assert.AreEqual("non_finite", Reason(Ack.Replace("\"ack_seq\":1", "\"ack_seq\":\r\n -1e400\n")), "after line breaks");
            Assert.AreEqual("integer_out_of_range", Reason(Ack.Replace("\"ack_seq\":1", "\n\"ack_seq\":\n-" + new string('9', 400))), "a long integer on a later line");
            Assert.AreEqual("integer_out_of_range", Reason(Ack.Replace("\"seq\":0", "\"seq\":18446744073709551616")), "2^64");
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"stamp_ns\":5", "\"stamp_ns\":-Infinity")), "the word is not a number");
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"seq\":0", "\"seq\" 1e400")), "the missing colon comes first");
            Assert.AreEqual("non_finite", Reason(Ack.Replace("\"ack_seq\":1", "\"ack_seq\":1e400x")), "Python converts the number before it sees the x");
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"seq\":0", "\"seq\":NaN,\"x\":1e400")), "the first problem decides");
            Assert.AreEqual("non_finite", Reason(Ack.Replace("\"seq\":0", "\"seq\":1e400,\"x\":NaN")), "the first problem decides");
        }

        [Test]
        public void NumbersNewtonsoftReadsButPythonRefusesAreMalformed()
        {
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"seq\":0", "\"seq\":01")), "leading zero (octal to Newtonsoft)");
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"seq\":0", "\"seq\":0x10")), "hex");
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"seq\":0", "\"seq\":.5")), "no digit before the point");
            Assert.AreEqual("malformed", Reason(Ack.Replace("\"seq\":0", "\"seq\":1.")), "no digit after the point");
            Assert.AreEqual("accepted", Reason(Ack.Replace("\"reason\":\"\"", "\"reason\":\"1e400 NaN \\\" 01\"")), "words inside a string are text");
        }

        [Test]
        public void NumbersInRangeAreNotRefused()
        {
            Assert.AreEqual("accepted", Reason(Ack.Replace("\"seq\":0", "\"seq\":9223372036854775807")), "int64 max");
            JToken t = StrictJson.Parse("[1e308, 1.5e-400, -9223372036854775808]");
            Assert.AreEqual(1e308, (double)t[0]);
            Assert.AreEqual(0.0, (double)t[1], "underflow is zero, as in Python");
            Assert.AreEqual(long.MinValue, (long)t[2]);
        }

        [Test]
        public void DuplicateNamesKeepTheLastValueAsPythonDoes()
        {
            JToken t = StrictJson.Parse("{\"a\":1,\"a\":2}");
            Assert.AreEqual(2, (int)t["a"]);
        }

        [Test]
        public void DateLikeStringsStayStrings()
        {
            JToken t = StrictJson.Parse("{\"a\":\"2026-12-14T10:00:00Z\"}");
            Assert.AreEqual(JTokenType.String, t["a"].Type);
        }

        [Test]
        public void StringLengthsCountCodePoints()
        {
            var v = SchemaValidator.Compile("{\"type\":\"string\",\"maxLength\":2}");
            Assert.IsNull(v.Check(new JValue("\U0001F600\U0001F600"), "s"), "two emoji are two characters for Python");
            Assert.IsNotNull(v.Check(new JValue("abc"), "s"));
        }

        [Test]
        public void OneOfNullOrObject()
        {
            var v = SchemaValidator.Compile("{\"oneOf\":[{\"type\":\"object\",\"required\":[\"a\"]},{\"type\":\"null\"}]}");
            Assert.IsNull(v.Check(JValue.CreateNull(), "g"));
            Assert.IsNull(v.Check(JObject.Parse("{\"a\":1}"), "g"));
            Assert.IsNotNull(v.Check(JObject.Parse("{}"), "g"));
        }

        [Test]
        public void ErrorsNameTheField()
        {
            var v = SchemaValidator.Compile(MessageSchemas.Payloads["tlx_answer"]);
            string err = v.Check(JObject.Parse("{\"prompt_id\":\"t\",\"set_index\":0,\"pairwise_choices\":[],\"ratings\":{\"mental\":33,\"physical\":0,\"temporal\":0,\"performance\":0,\"effort\":0,\"frustration\":0}}"), "payload");
            StringAssert.Contains("payload.ratings.mental", err);
            StringAssert.Contains("multiple of 5", err);
        }

        [Test]
        public void UnknownSchemaKeywordsFailLoudly()
        {
            Assert.Throws<System.ArgumentException>(() => SchemaValidator.Compile("{\"type\":\"string\",\"format\":\"date-time\"}"));
        }
    }
}
