using System;
using System.Collections.Generic;
using System.Linq;
using System.Text;
using Newtonsoft.Json;
using Newtonsoft.Json.Linq;

namespace Comanip.Headset.Protocol
{
    /// <summary>One decoded, validated message: the envelope fields and its payload as JSON.</summary>
    public sealed class Envelope
    {
        public string Type { get; private set; }
        public long Version { get; private set; }
        public long Seq { get; private set; }
        public long StampNs { get; private set; }
        public JObject Payload { get; private set; }

        /// <summary>Local monotonic ns when the frame was received (0 for messages built here).</summary>
        public long ReceivedNs { get; internal set; }

        public Envelope(string type, long version, long seq, long stampNs, JObject payload)
        {
            Type = type;
            Version = version;
            Seq = seq;
            StampNs = stampNs;
            Payload = payload;
        }

        /// <summary>The payload as its message class, e.g. <c>PayloadAs&lt;CmoPoseMsg&gt;()</c>.</summary>
        public T PayloadAs<T>()
        {
            try
            {
                return Payload.ToObject<T>(Codec.Serializer);
            }
            catch (JsonException exc)
            {
                throw new ProtocolException(RejectReasons.InvalidPayload, Type + ": " + exc.Message);
            }
        }

        public JObject ToJson()
        {
            return new JObject
            {
                { "type", Type }, { "version", Version }, { "seq", Seq }, { "stamp_ns", StampNs }, { "payload", Payload },
            };
        }
    }

    /// <summary>
    /// Bytes in, envelopes out, no sockets: the C# twin of protocols/codec.py. Checks run in the
    /// same order as in Python (size, JSON, envelope, version, type, payload) so a frame gets the
    /// same rejection reason on both sides.
    /// </summary>
    public static class Codec
    {
        /// <summary>Serializer settings shared by Newtonsoft 6 and 13: nulls written (the schemas require them), no date guessing.</summary>
        public static readonly JsonSerializer Serializer = JsonSerializer.Create(new JsonSerializerSettings
        {
            NullValueHandling = NullValueHandling.Include,
            DateParseHandling = DateParseHandling.None,
            FloatParseHandling = FloatParseHandling.Double,
            MissingMemberHandling = MissingMemberHandling.Error,
        });

        private static readonly SchemaValidator EnvelopeValidator = SchemaValidator.Compile(MessageSchemas.Envelope);

        private static readonly Dictionary<string, SchemaValidator> PayloadValidators =
            MessageSchemas.Payloads.ToDictionary(kv => kv.Key, kv => SchemaValidator.Compile(kv.Value));

        /// <summary>Every message type the protocol defines.</summary>
        public static IEnumerable<string> MessageTypes
        {
            get { return PayloadValidators.Keys; }
        }

        public static bool IsKnownType(string type)
        {
            return PayloadValidators.ContainsKey(type);
        }

        /// <summary>Throws unknown_type / invalid_payload unless <paramref name="payload"/> is valid for <paramref name="type"/>.</summary>
        public static void CheckPayload(string type, JToken payload)
        {
            SchemaValidator validator;
            if (!PayloadValidators.TryGetValue(type, out validator))
                throw new ProtocolException(RejectReasons.UnknownType, "unknown message type '" + type + "'");
            string err = validator.Check(payload, "payload");
            if (err != null)
                throw new ProtocolException(RejectReasons.InvalidPayload, type + ": " + err);
        }

        /// <summary>Parse and validate one frame; throws ProtocolException whose Reason says what is wrong.</summary>
        public static Envelope Decode(byte[] data, int maxBytes = ProtocolConstants.MaxMessageBytes, IList<int> versions = null)
        {
            if (data.Length > maxBytes)
                throw new ProtocolException(RejectReasons.Oversized, data.Length + " bytes > limit " + maxBytes);
            JToken token = StrictJson.Parse(data);
            string err = EnvelopeValidator.Check(token, "envelope");
            if (err != null)
                throw new ProtocolException(RejectReasons.Malformed, "bad envelope: " + err);
            var obj = (JObject)token;
            long version = AsLong(obj["version"]);
            var accepted = versions ?? ProtocolConstants.SupportedVersions;
            if (!accepted.Contains((int)Math.Min(version, int.MaxValue)))
                throw new ProtocolException(RejectReasons.WrongVersion,
                    "version " + version + " not in supported [" + string.Join(", ", accepted.Select(v => v.ToString()).ToArray()) + "]");
            string type = (string)obj["type"];
            CheckPayload(type, obj["payload"]);
            return new Envelope(type, version, AsLong(obj["seq"]), AsLong(obj["stamp_ns"]), (JObject)obj["payload"]);
        }

        /// <summary>An integer-valued token (fastjsonschema also accepts 3.0 as an integer).</summary>
        private static long AsLong(JToken token)
        {
            return token.Type == JTokenType.Integer ? (long)token : (long)(double)token;
        }

        /// <summary>A message class (or JObject) as a payload object, checked to hold only finite numbers.</summary>
        public static JObject ToPayload(object message)
        {
            var obj = message as JObject ?? JObject.FromObject(message, Serializer);
            foreach (var value in obj.Descendants().OfType<JValue>())
                if (value.Type == JTokenType.Float && (double.IsNaN((double)value) || double.IsInfinity((double)value)))
                    throw new ProtocolException(RejectReasons.InvalidPayload, "payload " + value.Path + " is not a finite number");
            return obj;
        }

        public static byte[] Encode(Envelope envelope)
        {
            byte[] data = Encoding.UTF8.GetBytes(envelope.ToJson().ToString(Formatting.None));
            if (data.Length > ProtocolConstants.MaxMessageBytes)
                throw new ProtocolException(RejectReasons.Oversized, envelope.Type + ": " + data.Length + " bytes > limit " + ProtocolConstants.MaxMessageBytes);
            return data;
        }
    }

    /// <summary>Stamps and serialises one sender's messages: one sequence counter per sender, never reset.</summary>
    public sealed class MessageEncoder
    {
        private readonly Func<long> _clockNs;
        private long _seq;

        public int Version { get; set; }

        public MessageEncoder(Func<long> clockNs, int version = ProtocolConstants.ProtocolVersion)
        {
            _clockNs = clockNs;
            Version = version;
        }

        /// <summary>The seq the next message will carry.</summary>
        public long NextSeq
        {
            get { return _seq; }
        }

        /// <summary>Build and validate the next message; a bad payload here is a local bug and throws.</summary>
        public Envelope Message(string type, object payload)
        {
            JObject body = Codec.ToPayload(payload);
            Codec.CheckPayload(type, body);
            var env = new Envelope(type, Version, _seq, _clockNs(), body);
            _seq++;
            return env;
        }

        public byte[] Encode(string type, object payload)
        {
            return Codec.Encode(Message(type, payload));
        }
    }

    /// <summary>
    /// Receive side of one link: decode, reject with a reason, count by reason. A bad frame from
    /// the server is never a crash and never silently accepted.
    /// </summary>
    public sealed class Inbox
    {
        private readonly HashSet<string> _expected;
        private readonly Dictionary<string, int> _rejected = new Dictionary<string, int>();

        public string Link { get; private set; }
        public int Accepted { get; private set; }

        /// <summary>Reason and detail of the last rejected frame (null before any).</summary>
        public string LastRejectReason { get; private set; }
        public string LastRejectDetail { get; private set; }

        public Inbox(string link, IEnumerable<string> expected = null)
        {
            Link = link;
            _expected = expected == null ? null : new HashSet<string>(expected);
        }

        public int RejectedCount(string reason)
        {
            int n;
            return _rejected.TryGetValue(reason, out n) ? n : 0;
        }

        public int RejectedTotal
        {
            get { return _rejected.Values.Sum(); }
        }

        /// <summary>The envelope, or null when rejected (see <see cref="LastRejectReason"/>).</summary>
        public Envelope Accept(byte[] data, long receivedNs)
        {
            try
            {
                var env = Codec.Decode(data);
                if (_expected != null && !_expected.Contains(env.Type))
                    throw new ProtocolException(RejectReasons.UnknownType, "type '" + env.Type + "' is not expected on link " + Link);
                env.ReceivedNs = receivedNs;
                Accepted++;
                return env;
            }
            catch (ProtocolException exc)
            {
                Reject(exc.Reason, exc.Message);
                return null;
            }
        }

        /// <summary>Count a rejection found outside the codec (e.g. a topic frame that does not match the type).</summary>
        public void Reject(string reason, string detail)
        {
            int n;
            _rejected.TryGetValue(reason, out n);
            _rejected[reason] = n + 1;
            LastRejectReason = reason;
            LastRejectDetail = Link + ": " + detail;
        }
    }
}
